"""Geometry and data: the camera model and pose convention, the RGB-D sequence, the frames step
(ingest) and the compiled depth conversions."""
