"""Raw data -> GNM trajectories: RECON HDF5 files and ROS1 bags, plus train/test splits.

`recon.import_recon(...)`, `rosbag.import_rosbags(...)` and `split.make_split(...)` are the entry
points; `common` holds what both importers share (image crop/resize, atomic trajectory folders,
per-input manifests for resuming, the parallel driver and the summary).
"""
