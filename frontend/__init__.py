"""Front end: two RGB-D frames in, relative camera motion plus 6x6 covariance out.

The front end never imports the back end; `cemslam.slam.pipeline` wires them together.
"""
