# R_rgb from the dataset's 2D ground truth: the paper's "Ours+" setting. Needs 2D labels.
backend: oracle
