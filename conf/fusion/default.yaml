# Label fusion of the consistent masks onto the TSDF mesh (tasks/segmentation/label_fusion.py).
mode: count              # count | bayes (probability-weighted votes)
depth_tol_m: 0.05        # a vertex is seen in a keyframe when |depth - z| < tol_m + tol_rel * z
depth_tol_rel: 0.02
min_instance_vertices: 50
transfer_distance_m: 0.05  # scoring: GT vertices with no reconstructed vertex this near are unlabelled
