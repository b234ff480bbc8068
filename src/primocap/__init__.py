"""primocap: markerless performance capture from untracked, sparse 3D point-cloud sequences.

The method is the one of Marsot, Wuhrer, Franco and Olivier (2022): a motion prior made of a
sequence of latent primitives, decoded implicitly in time, a point-cloud encoder that maps
point-cloud sequences into its latent space, and latent optimisation against Chamfer distance.

Conventions, for the whole package:
- world frame: Z up, metres, seconds; a body at rest faces -Y (Anny's frame);
- rotations: (..., 3, 3) matrices acting on column vectors; the 6D representation is the first
  two *columns* of the matrix (see :mod:`primocap.geometry.rotations`);
- local joint rotations are expressed in world-aligned rest axes (SMPL's convention): the world
  rotation of joint j is ``G_j = G_parent(j) @ R_j``.
"""

__version__ = "0.1.0"
