"""The fault-injection campaign (issue 27): every failure mode of the parts around the
detector (the service's own stalls, the CAN bus, the ESC nodes, the clock, MAVLink, the broker,
the disk) crossed with five flight phases, healthy and with a real fault occurring during it,
over many seeds, in virtual time: the real DroneCAN frames and decoder, the Session, the
Pipeline, the response stage, the mock PX4's MAVLink bytes through the service's source gate,
the MQTT outbox and the recorder.

- :mod:`~companion.campaign.phases`: the flight phases (throttle and the flight controller's
  state);
- :mod:`~companion.campaign.modes`: the failure modes, what each does and what it leaves
  observable;
- :mod:`~companion.campaign.world`: one flight, its failure and its fault, and what it did;
- :mod:`~companion.campaign.runner`: a healthy flight forked into every scenario at the onset;
- :mod:`~companion.campaign.report`: the judgement (false actions, detections, delays, named
  blindness) and the table of docs/evaluation.md;
- :mod:`~companion.campaign.command`: ``companion evaluate faults``.
"""
