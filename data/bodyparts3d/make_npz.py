"""Convert the BodyParts3D OBJ files of ``../shared/data/bodyparts3d/`` into the compact binary
form bundled here: one ``<part>.npz`` per part with ``vertices`` (float32, millimetres, the OBJ's
``v`` positions as read, seams included) and ``faces`` (int32), plus the OBJ's header comment
(licence notice, FMA id, names) as ``header``. Nothing is merged, moved or dropped: the loader
cleans these exactly as it cleans the OBJ files. Run from the repository root:
``python data/bodyparts3d/make_npz.py ../shared/data/bodyparts3d``.
"""

import sys
from pathlib import Path

import numpy as np
import trimesh


def main(src: str) -> None:
    out = Path(__file__).resolve().parent
    for obj in sorted(Path(src).glob("*.obj")):
        tm = trimesh.load(obj, process=False, force="mesh")
        header = "".join(line for line in obj.read_text().splitlines(True) if line.startswith("#"))
        np.savez_compressed(out / f"{obj.stem}.npz", vertices=np.asarray(tm.vertices, np.float32),
                            faces=np.asarray(tm.faces, np.int32), header=np.array(header))
        print(obj.stem, len(tm.vertices), len(tm.faces))


if __name__ == "__main__":
    main(sys.argv[1])
