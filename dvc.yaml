# DVC pipeline: filled in by the DVC issue. Until then `make run` runs the stages in order.
stages: {}
