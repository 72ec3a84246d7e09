"""Evaluation of the model and the detector: the thesis' accuracy study and the detection
benchmark (``companion evaluate``)."""
