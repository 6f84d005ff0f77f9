"""The files a synthetic world writes keep their bytes: a small world's frames, labels and vehicle files hashed
against ``tests/golden/world_bytes.json`` (files added since, and the marker, whose format version moves, aside).
``python tests/test_world_bytes.py`` rewrites the record from the code as it is."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from df3.data.synthetic import MARKER, SyntheticCityConfig, generate

GOLDEN = Path(__file__).parent / "golden" / "world_bytes.json"
CFG = {"image_size": [64, 64], "num_sequences": {"train": 2, "val": 1}, "label_all_frames": True}


def hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != MARKER}


def test_the_files_written_before_keep_their_bytes(tmp_path):
    record = json.loads(GOLDEN.read_text())
    now = hashes(generate(SyntheticCityConfig.from_dict(record["config"]), tmp_path / "world"))
    assert record["files"], "empty record"
    changed = sorted(k for k, v in record["files"].items() if now.get(k) != v)
    assert not changed, f"{len(changed)} of {len(record['files'])} files changed, e.g. {changed[:3]}"


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        files = hashes(generate(SyntheticCityConfig.from_dict(CFG), Path(tmp) / "world"))
    GOLDEN.write_text(json.dumps({"config": CFG, "files": files}, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}: {len(files)} files", file=sys.stderr)
