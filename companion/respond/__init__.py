"""The response stage: policy, stage and the safety maths it uses (thesis 5.3). Pure and
synchronous: no I/O, no clock of its own."""
