"""The data of the 1600-image switch table, the paper recipe at 4000 images and the 1000-scene oracle
(docs/bench/depth-small-objects-cpu.md): scenes 0..N-1 of small-objects seed 0 at 256x128, as
`mbrig bench depth --budget cpu` renders them. Scenes 0-239 are the bench's set; split240.json is
its split (200-239 test), splitbig.json trains on every other scene (N = 1040: 1000 scenes).

    cd OUT && python docs/bench/experiments/make_big_data.py 1040
"""
import json
import sys
from pathlib import Path

from mbrig.formats.rectified import RectifiedSet
from mbrig.train.virtual_sets import write_virtual_set

n = int(sys.argv[1])
data = Path("data/small-objects-256x128-seed0")
write_virtual_set(data, n, preset="small-objects", size=(256, 128), seed=0, positions_mm=(0, 2, 10))
ids = RectifiedSet(data).scene_names(digits_only=True)[:n]
test = ids[200:240]
Path("split240.json").write_text(json.dumps({"train": ids[:200], "val": [], "test": test}))
Path("splitbig.json").write_text(json.dumps({"train": ids[:200] + ids[240:], "val": [], "test": test}))
print(len(ids), "scenes;", len(ids) - len(test), "in splitbig's train split")
