"""MAVLink: the MAVSDK v4 link to PX4 (:mod:`.link`), the commands it sends
(:mod:`.commands`) and the vehicle state it reads (:mod:`.state`)."""
