import os

# Headless rendering for any test that draws; set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
