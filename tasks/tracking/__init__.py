"""Camera tracking (paper section III): the pose step, the CPU ICP tracker (frame pyramid, kernels,
Manhattan structure, warm-up), relocalisation, loop closure, and the keyframes the semantic steps
consume."""
