"""`companion demo`: the SITL demo (docs/demo.md)."""
