"""The labelled test fixtures shipped in models/fixtures/ (random weights, never trained).

``python -m companion.model.fixtures`` rewrites them; a test checks that the shipped files
are exactly what this code makes, so a fixture can never quietly become something else.
"""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

from companion.model.format import Model, save_model
from companion.model.randomize import random_model

FIXTURES: dict[str, Model] = {}


def fixture_models() -> dict[str, Model]:
    """name -> model of every shipped fixture."""
    if not FIXTURES:
        FIXTURES["random-rnn-1x72.npz"] = random_model("rnn", (72,), seed=0)
    return FIXTURES


def fixture_path(name: str = "random-rnn-1x72.npz") -> Path:
    """Where the installed package keeps a fixture."""
    return Path(str(resources.files("companion._models.fixtures") / name))


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else Path(__file__).resolve().parents[2] / "models" / "fixtures"
    for name, model in fixture_models().items():
        print(save_model(out / name, model))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
