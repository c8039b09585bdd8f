"""Pure, batched tensor geometry: SE(2) robot poses, cameras, fundamental matrices, epipolar terms.

Conventions (see docs/conventions.md): world z up; robot frame x forward, y left; camera axes as
OpenCV (x right, y down, z forward); pixel centres at integer coordinates; T_a_b maps points in
frame b to frame a.
"""
