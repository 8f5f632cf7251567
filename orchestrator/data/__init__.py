"""Data: camera models, the KITTI-360 rig, the synthetic world, adapters and loaders."""
