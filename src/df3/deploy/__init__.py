"""Deployment: the forecaster in a perception loop (the stream), the frames it reads, a planner hook."""
