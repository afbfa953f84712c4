"""mjx_loco: terrain-aware bipedal locomotion on MuJoCo-MJX (Castillo, Lodha, Hereid).

Modules, each readable on its own:
  terrain     Table II terrain families as height arrays (JAX, jit/vmap-able)
  heightmap   the 20x40 local height map of section II-A, sampled bilinearly
  dataset     kinematic collection of the 360k-map dataset, cached on disk
  vae         the Flax CNN-VAE of section II-B/C and its training / ablation
  qp          batched OSQP-style ADMM for dense QPs (the TSID solver)
  control     swing trajectories (section III-D) and TSID (section III-E)
  robot       the Digit-like biped (MJCF in assets/)
  env         the batched MJX environment (section III-A/B/C/F)
"""
from pathlib import Path

__version__ = "0.1.0"

# assets/ sits next to the package in the repository (editable install).
ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
