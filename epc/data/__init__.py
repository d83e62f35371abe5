"""Data: everything that turns files or the synthetic world into samples.

- base: SnippetDataset and the helpers every loader shares (to_chw, to_map, resize_image,
  scale_intrinsics_to_size, the field-of-view default intrinsics);
- kitti: KITTI raw snippets, the 2012/2015 flow folders, odometry;
- sintel: MPI-Sintel; make3d: the Make3D test set;
- footage: one's own footage, a folder of frames or a video file;
- io: the file formats (images, KITTI PNGs, .flo, calibration, velodyne, poses);
- synthetic: the built-in driving world with exact ground truth (world, render, dataset).

Layer rule: modules here import only epc.geometry, epc.atomic, epc_ops, numpy, cv2 and torch (and each
other), never models, losses, training or evaluation code.
"""
