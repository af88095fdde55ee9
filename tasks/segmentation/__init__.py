"""Consistent 2D semantic masks (paper section IV): the label space, the segmenters R_rgb behind one
interface, the geometric segmentation R_d, the sparse semantic object map, and label fusion."""
