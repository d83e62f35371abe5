"""EPC++: unsupervised joint learning of depth, ego-motion, optical flow and
moving-object segmentation from video, on top of the C++ operators in epc_ops."""
