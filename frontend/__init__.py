"""Front end: two RGB-D frames in, relative camera motion plus 6x6 covariance out.

`registry` lists the front ends by name (``frontend.method``); `protocol.FrontEnd` is what each of them
offers and `protocol.make_frontend` builds the one a config names. The front end never imports the back end;
`cemslam.slam.pipeline` wires them together.
"""
