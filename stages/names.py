"""Names the command line offers before anything heavy is imported (a user feels a slow ``--help``)."""

METHODS = ("ls", "ekf", "fsdi", "npfsi")
NOISE_KINDS = ("none", "gaussian", "poisson")
TRACKERS = ("velocity", "flow", "register", "fused")
