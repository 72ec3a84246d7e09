"""CAN frames as NumPy records, the layout of the C path's ``cmp_can_frame`` (``cext/cmp_can.h``).

The live path reads frames in C (SocketCAN, socketcand) and never builds a Python object per
frame. Where frames do come as python-can messages (the slcan and virtual buses, a log), they are
packed here into :data:`FRAME_DTYPE` records, one burst at a time, and handed to the C decoder in
one call (:func:`frames_from_messages`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Final

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import can

EXTENDED: Final = 1
"""``flags``: a 29-bit id (``CMP_CF_EXTENDED``)."""
ERROR: Final = 2
"""``flags``: an error frame (``CMP_CF_ERROR``)."""
REMOTE: Final = 4
"""``flags``: a remote frame (``CMP_CF_REMOTE``)."""
FD: Final = 8
"""``flags``: a CAN FD frame (``CMP_CF_FD``)."""

FRAME_DTYPE: Final = np.dtype(
    [
        ("t", "f8"),
        ("can_id", "u4"),
        ("flags", "u1"),
        ("dlc", "u1"),
        ("n", "u1"),
        ("pad", "u1"),
        ("data", "u1", (8,)),
    ]
)
"""One frame: the interface's receive stamp (s), the id bits, ``flags``, the DLC as reported,
the number of data bytes carried (at most 8 are kept) and the data."""


def frames_from_messages(messages: Sequence[can.Message]) -> NDArray[np.void]:
    """python-can messages as :data:`FRAME_DTYPE` records (``timestamp`` as ``t``)."""
    out = np.zeros(len(messages), FRAME_DTYPE)
    for k, msg in enumerate(messages):
        data = bytes(msg.data) if msg.data is not None else b""
        n = len(data)
        rec = out[k]
        rec["t"] = msg.timestamp
        can_id = msg.arbitration_id
        # beyond 29 bits (or negative): bad_id; kept out of range, never wrapped into it
        rec["can_id"] = can_id if 0 <= can_id <= 0xFFFFFFFF else 0xFFFFFFFF
        rec["flags"] = (
            (EXTENDED if msg.is_extended_id else 0)
            | (ERROR if msg.is_error_frame else 0)
            | (REMOTE if msg.is_remote_frame else 0)
            | (FD if msg.is_fd else 0)
        )
        rec["dlc"] = min(max(int(msg.dlc), 0), 255)  # a negative DLC: bad_dlc, as any other
        rec["n"] = min(n, 255)
        rec["data"][: min(n, 8)] = np.frombuffer(data[:8], np.uint8)
    return out
