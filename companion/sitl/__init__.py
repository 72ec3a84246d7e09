"""Everything that stands in for hardware: the mock PX4, the simulated DroneCAN ESC nodes
and aircraft, the socketcand relay, the synthetic fleet. Tests, the demo and benchmarks only."""
