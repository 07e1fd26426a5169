"""From demos to a motion plan: the I/O side (reading demos, running trackers, caching,
writing plans). The maths is in `robotap.algorithms` (segmentation, active points,
clustering)."""
