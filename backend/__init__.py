"""Back end: GTSAM pose graph over the front end's relative motions."""
