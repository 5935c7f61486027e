"""Collect RESULT.json of the exp12 runs into the table of docs/bench/recipes-and-far-bias.md (markdown)."""
import json
import sys
from pathlib import Path

rows = []
for f in sorted(Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/exp12runs").glob("*/RESULT.json")):
    d = json.loads(f.read_text())
    from mbrig.train.recipe import Recipe
    dflt = Recipe().to_dict()
    on = [k if isinstance(v, bool) else f"{k}={v:g}" for k, v in d["recipe"].items() if v != dflt[k]]
    sw = ("fast: " if d["switches"] == "fast" else "") + (", ".join(on) or "paper")
    rows.append(f"| {d['model']} | {sw} | {d['images']} | {d['0.1-0.5']:.3f} | {d['0.5-2']:.3f} | **{d['0.1-2']:.3f}** | "
                f"{d['median_disp_px']:.2f} | {f.parent.name} |")
print("| model | switches | images | 0.1-0.5 m | 0.5-2 m | 0.1-2 m | median pred. disp (px) | run |")
print("|---|---|---:|---:|---:|---:|---:|---|")
print("\n".join(rows))
