"""Write pointface/data/ict-face20.npz: the skin (face, head, neck) of ICT-FaceKit's neutral mesh,
its 20 identity modes and 3 expression blendshapes from ../shared/models/ict-facekit, as a
pointface .npz model.

The ICT modes are orthogonal over the whole 26,719-vertex mesh only, so on the skin they are
re-expressed as an orthonormal basis times standard deviations (an SVD of the modes scaled by
their sigmas): the same 20-dimensional space of faces, in pointface's convention. The file holds
plain arrays (np.load with allow_pickle=False reads it); ICT-FaceKit is MIT-licensed
(pointface/data/LICENSE-ict-facekit). Usage: python scripts/make_ict_subset.py
"""
from pathlib import Path

import numpy as np

from pointface.models import load_model
from pointface.models.ict import HEAD_END

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT.parent / "shared" / "models" / "ict-facekit"


def main():
    model = load_model(SOURCE / "FaceXModel")
    n = HEAD_END
    scaled = model.basis.reshape(model.n_vertices, 3, -1)[:n].reshape(3 * n, -1) * model.sigma
    u, s, _ = np.linalg.svd(scaled, full_matrices=False)
    keep = model.triangles[(model.triangles < n).all(axis=1)]
    # Blendshapes (jawOpen, eyeBlink_L/R): each offset restricted to the skin, weight 1 = full.
    offsets = (model.expression_basis.reshape(model.n_vertices, 3, -1)[:n].reshape(3 * n, -1)
               * model.expression_sigma)
    e_sigma = np.linalg.norm(offsets, axis=0)
    out = ROOT / "pointface" / "data" / "ict-face20.npz"
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, name=np.array("ICT-FaceKit skin (20 identities, 3 blendshapes; pointface subset)"),
                        mean=model.mean[:n].astype(np.float32), basis=u.astype(np.float32),
                        sigma=s.astype(np.float32), triangles=keep.astype(np.int32),
                        landmark_names=np.array(list(model.landmarks)),
                        landmark_index=np.array(list(model.landmarks.values())),
                        expression_basis=(offsets / e_sigma).astype(np.float32),
                        expression_sigma=e_sigma.astype(np.float32),
                        expression_names=np.array(model.expression_names),
                        expression_kind=np.array(model.expression_kind))
    (out.parent / "LICENSE-ict-facekit").write_text((SOURCE / "LICENSE").read_text())
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {n} vertices, {len(keep)} triangles, "
          f"sigma {np.round(s[:5], 1)} mm ...")


if __name__ == "__main__":
    main()
