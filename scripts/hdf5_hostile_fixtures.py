#!/usr/bin/env python3
"""PH2D-shaped HDF5 files whose headers state sizes their bytes do not hold, written by h5py.

A chunked dataset whose chunks were never written occupies nothing in the file, so a
few-kilobyte file can declare terabytes. A reader that allocates what the header states
(``read_raw`` of the whole dataset) aborts the process; ``ingest-human`` must quarantine
the episode with the dataset's name instead (``hp_core::h5shape``). Written into
``tests/data/ph2d/broken/`` beside ``ph2d_fixtures.py``'s one-defect files:

* ``sparse_4tib_tables.hdf5``: ``action`` and ``observation.state`` float32
  (2**33, 128) — 4 TiB each — chunked (1024, 128), no chunk written.
* ``sparse_image_rows.hdf5``: valid 6-frame float32 tables (zeros), and
  ``observation.image.left`` uint8 (6, 8 MiB) chunked, never written: 48 MiB stated, 0
  bytes stored (under the 16 MiB row limit, so only the inflation bound catches it).

Usage: ``python scripts/hdf5_hostile_fixtures.py [OUT_DIR]`` (default tests/data/ph2d/broken).
Needs h5py and numpy.
"""
import sys
from pathlib import Path

import h5py
import numpy as np


def attrs(f: h5py.File, what: str) -> None:
    f.attrs["sim"] = np.bool_(False)
    f.attrs["description"] = "hostile fixture: " + what
    f.attrs["embodiment"] = "human_zed"


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "tests/data/ph2d/broken")
    out.mkdir(parents=True, exist_ok=True)
    with h5py.File(out / "sparse_4tib_tables.hdf5", "w") as f:
        attrs(f, "4 TiB tables declared, none stored")
        for k in ("action", "observation.state"):
            f.create_dataset(k, shape=(2**33, 128), dtype="f4", chunks=(1024, 128),
                             track_times=False)
    with h5py.File(out / "sparse_image_rows.hdf5", "w") as f:
        attrs(f, "48 MiB of image rows declared, none stored")
        for k in ("action", "observation.state"):
            f.create_dataset(k, data=np.zeros((6, 128), dtype=np.float32), track_times=False)
        f.create_dataset("observation.image.left", shape=(6, 8 << 20), dtype="u1",
                         chunks=(1, 1 << 20), track_times=False)
    for p in sorted(out.glob("sparse_*.hdf5")):
        with h5py.File(p, "r") as f:
            for k, d in f.items():
                print(f"{p.name}: {k} {d.shape} {d.dtype}, {d.id.get_storage_size()} bytes stored")
        print(f"{p.name}: {p.stat().st_size} bytes on disk")


if __name__ == "__main__":
    main()
