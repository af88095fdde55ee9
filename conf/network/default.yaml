# The 2D-3D network's inference (flows/network_steps.py), after the semantic steps.
# checkpoint: a tasks/nn/checkpoints.py file (it holds the network's config); null = not run.
# The default is the small network shipped in checkpoints/ (trained on synthetic rooms: see its README).
checkpoint: ${semrecon_root:}/checkpoints/synthetic_small.pt
masks: consistent          # the views' label maps: consistent (masks step) | raw (segment step) | oracle (GT labels)
num_views: 5               # keyframes per scene the network sees (the paper uses 5)
view_selection: coverage   # which: coverage (together see the most voxels) | spread (evenly over the sequence)
classes: all               # a voxel's label: the best of all classes | views (of those the views' masks show)
transfer_distance_m: 0.05  # scoring: GT vertices with no reconstructed vertex this near are unlabelled
device: cpu                # cpu | cuda (not in the cache keys)
threads: 1                 # torch intra-op threads (not in the cache keys)
