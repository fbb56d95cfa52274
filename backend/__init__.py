"""Back end: a GTSAM pose graph over the front end's relative motions.

`pose_graph.PoseGraph` is the graph (keyframes as variables, the frames between them folded into one factor by
`segments`; `incremental` runs ISAM2 at every keyframe, `gtsam_convert` is the numpy/GTSAM boundary);
`model_tracking` aligns keyframes to a TSDF of the earlier ones; `loop_closure` finds and verifies revisits;
`mapping` writes the fused map.
"""
