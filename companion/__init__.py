"""companion: onboard fault diagnosis of UAV motors and propellers."""
