"""The fixed data of the exp12 measurements: small-objects at 256x128 (the bench's renders, default
realism), scenes 0..N-1 (seed 0), split: the last 20 scenes test, the rest train.
    MBRIG_RENDER_THREADS=1 nice -n 5 .venv/bin/python tools/experiments/make_data.py /tmp/exp12data/so 120
"""
import sys
from pathlib import Path

from mbrig.tools.depth_experiment import write_split_file
from mbrig.train.virtual_sets import write_virtual_set

out, n = Path(sys.argv[1]), int(sys.argv[2])
write_virtual_set(out, n, preset="small-objects", size=(256, 128), seed=0, positions_mm=(0, 2, 10))
ids = sorted(p.name for p in (out / "rectified").iterdir() if p.is_dir() and p.name.isdigit())[:n]
train, test = write_split_file(out.parent / (out.name + "_split.json"), ids, 20)
print(len(train), "train", len(test), "test")
