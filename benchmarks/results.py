"""Writing a benchmark's result: the JSON file its command names (``--json PATH``), its folder made if needed."""
from __future__ import annotations

import json
from pathlib import Path


def write_json(res: dict, path) -> None:
    """``res`` as indented JSON (one trailing newline) at ``path``; nothing when ``path`` is None."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(res, indent=1) + "\n")
