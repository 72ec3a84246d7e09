"""Training data: windows from CSV recordings (``windows``), and the ``companion dataset``
command (``command``).

Nothing is re-exported here: ``companion --help`` imports :mod:`companion.dataset.command`,
and with it this package, so this file stays free of NumPy.
"""
