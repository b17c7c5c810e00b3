"""Where gr-afar finds the shared real flight records."""
from __future__ import annotations

import os
from pathlib import Path

_REPO = Path(__file__).resolve().parents[3]


def testbed_dir(required: bool = True) -> Path | None:
    """The folder of real AFAR flight records: $AFAR_DATA, else ../shared/data/afar-testbed beside the
    repository, else /work/shared/data/afar-testbed."""
    cands = []
    if os.environ.get("AFAR_DATA"):
        cands.append(Path(os.environ["AFAR_DATA"]))
    cands += [_REPO.parent / "shared" / "data" / "afar-testbed", Path("/work/shared/data/afar-testbed")]
    for c in cands:
        if (c / "challenge-flights.json").is_file():
            return c
    if required:
        raise FileNotFoundError("AFAR flight records not found; set AFAR_DATA to the afar-testbed folder "
                                f"(looked in {', '.join(map(str, cands))})")
    return None


def repo_dir() -> Path:
    return _REPO
