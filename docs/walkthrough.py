# %% [markdown]
# # pointface from a notebook
#
# A walkthrough on the real Kinect v2 frames in `data/`: fit one frame and look at it, fit a
# folder of people into a table, enrol and identify. Every cell is plain Python (open it as a
# notebook with jupytext, or run it as a script: `python docs/walkthrough.py`; the tests run it).
# Outputs go to `$POINTFACE_WALKTHROUGH_OUT` (default: a temporary folder).

# %%
import os
import tempfile
from pathlib import Path

import pointface
from pointface import (Gallery, enrol_files, fit_dataset, fit_figure, fit_file, fitted_depth,
                       identify_files, load_model, person_frames, to_frame)

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(os.environ.get("POINTFACE_WALKTHROUGH_OUT") or tempfile.mkdtemp(prefix="pointface-"))
OUT.mkdir(parents=True, exist_ok=True)
print([name for name in dir(pointface) if not name.startswith("_")][:8], "...")

# %% [markdown]
# ## One frame: fit, check, look
# `fit_file` uses the CLI's defaults (the packaged ICT-FaceKit model, Gauss-Newton with 20
# components, the scan's `.intrinsics.json` sidecar). A fit says whether it worked.

# %%
model = load_model("default")
result, face = fit_file(ROOT / "data" / "kinect2-faces" / "person01_07.png", model)
print(result.status, result.camera["source"])
print("RMSE", round(result.metrics["rmse_mm"], 2), "mm; first coefficients",
      [round(a, 2) for a in result.shape_coefficients[:4]])
figure = fit_figure(face.depth_mm, fitted_depth(face, model, result), OUT / "fit.png",
                    title="person01, frame 07")  # a Figure: a notebook shows it inline
mesh = result.to_open3d(model)  # an Open3D TriangleMesh, camera frame, mm
cloud = face.to_open3d()        # the scan's points
print(len(mesh.vertices), "mesh vertices,", len(cloud.points), "scan points")

# %% [markdown]
# ## A folder of people into a table
# `person_frames` reads the `person/frame.png` layout; `fit_dataset` fits every frame into a
# pandas DataFrame (status, quality, pose, coefficients a1..a20, timings).

# %%
# (`workers=2` fits in two processes; in a script, put the calls under
# `if __name__ == "__main__":`, as multiprocessing requires: workers start as fresh processes)
table = fit_dataset(person_frames(ROOT / "data" / "people"))
print(table[["scan", "person", "status", "quality", "rmse_mm"]].to_string(index=False))
print(to_frame([result])[["scan", "status", "a1", "a2"]])

# %% [markdown]
# ## Enrol and identify
# The first three frames of each person go into a gallery (SQLite, no pickles); the fourth
# frame of each is the probe. Answers are open-set: a stranger would come back unknown. With
# three enrolled frames of real Kinect v2 crops they are not always right (about 8 in 10 on the
# full data set: BENCHMARKS.md "Recognition").

# %%
gallery = Gallery(OUT / "gallery.sqlite")
for person in ("person01", "person03", "person05"):
    frames = sorted((ROOT / "data" / "people" / person).glob("*.png"))
    report = enrol_files(gallery, person, frames[:3])
    print(person, "enrolled", report.added, "refused", len(report.refused))
probes = [ROOT / "data" / "people" / p / "22.png" for p in ("person01", "person03", "person05")]
for answer in identify_files(gallery, probes):
    m = answer.match
    print(Path(answer.scan).parent.name, "->", answer.person,
          f"(best {m.best}, evidence {m.evidence:+.1f}, limit {m.threshold:+.1f})" if m else answer.status)
print(gallery.to_frame()[["person", "path", "quality"]].head())
