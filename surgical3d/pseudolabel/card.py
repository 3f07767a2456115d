"""The dataset card (README.md with Hugging Face YAML front matter) and preview of a
pseudo-labelled dataset: left | right | kept depth | confidence."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from .. import shards


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_preview(out: Path, path: Path, n: int = 6) -> Path | None:
    """Contact sheet of the first ``n`` rows: left | right | kept depth | confidence."""
    import cv2
    import pyarrow.parquet as pq

    from ..card import colorize_depth

    lines = []
    for f in sorted((out / "data").glob("*.parquet")):
        for row in pq.read_table(f).slice(0, n - len(lines)).to_pylist():
            left = shards.decode_image(row["left_image"])
            conf = shards.decode_image(row["left_confidence"]).astype(np.float64) * row["confidence_scale"]
            tiles = [
                left,
                shards.decode_image(row["right_image"]),
                colorize_depth(shards.decode_depth(row["left_depth"], row["depth_scale"])),
                np.repeat((conf * 255).astype(np.uint8)[..., None], 3, -1),
            ]
            h, w = left.shape[:2]
            th = max(1, round(h * 256 / w))
            lines.append(np.concatenate([cv2.resize(t, (256, th), interpolation=cv2.INTER_AREA) for t in tiles], 1))
        if len(lines) >= n:
            break
    if not lines:
        return None
    width = max(x.shape[1] for x in lines)
    sheet = np.concatenate([np.pad(x, ((0, 2), (0, width - x.shape[1]), (0, 0))) for x in lines], 0)
    cv2.imwrite(str(path), sheet[..., ::-1])
    return path


def write_card(out: Path, manifest: dict[str, Any]) -> Path:
    """README.md dataset card for pseudo-labels: YAML front matter, summary, recordings, options."""
    yaml = ["---", "configs:", "- config_name: default", "  data_files:"]
    for split in manifest["splits"]:
        yaml += [f"  - split: {split}", f"    path: data/{split}-*.parquet"]
    yaml += ["tags:", "- surgical", "- stereo", "- depth", "- pseudo-labels", "- surgical3d", "---", ""]
    recs = "\n".join(
        f"| `{r['relpath']}` | {r['layout']} | {r['stats']['candidates']} | {r['stats']['rows']} | "
        f"{r['baseline_m'] * 1e3:.2f} |"
        for r in manifest["recordings"].values()
    )
    bad = "\n".join(f"- `{s['path']}`: {s['reason']}" for s in manifest["skipped_inputs"]) or "none"
    body = f"""# surgical3d pseudo-labelled dataset

Made by {manifest["created_by"]} (schema v{manifest["schema_version"]}): rectified real stereo
endoscopic frames with confidence-filtered z-depth (left view) and the full confidence map.

![preview](preview.png)

{manifest["num_rows"]} pairs, {sum(e["bytes"] for e in manifest["shards"]) / 1e6:.1f} MB.
Options sha256 `{manifest["recipe_sha256"]}`.

| recording | layout | candidate frames | rows | baseline (mm) |
|---|---|---|---|---|
{recs}

Skipped inputs: {bad}

## Conventions
{chr(10).join(f"- {k}: {v}" for k, v in manifest["conventions"].items())}

## Re-filtering
`left_confidence * confidence_scale` is the labeler's confidence on every pixel; `left_depth`
holds the pixels that passed `params.threshold`, the depth range and the masks. A stricter
threshold needs no relabelling.

## Options
```
{manifest["recipe"].rstrip()}
```
"""
    path = out / "README.md"
    _atomic_write(path, "\n".join(yaml) + body)
    return path
