"""pose-fusion: tag fixes of one machine -> MachinePose (offline batch and the bus service)."""
