"""``${semrecon_step_graph:}`` in ``semrecon run --help`` (``conf/hydra/help/semrecon.yaml``): the step
table of ``flows.pipeline``, as text. Registered when ``flows.cli`` is imported; the table (and the
step modules it imports) is read only when the help is printed.
"""

import sys

from omegaconf import OmegaConf


def step_graph() -> str:
    # Hydra resolves the help template while it composes every run's config, not only for --help,
    # and the table imports the step modules (zarr, the segmenters): 2.8 s before the run's first
    # line (5.2 s instead of 2.0 s at load 6). So the table is built only when the help is printed.
    if not {"--help", "-h"} & set(sys.argv[1:]):
        return ""
    from flows.pipeline import describe

    return "\n".join(describe())


OmegaConf.register_new_resolver("semrecon_step_graph", step_graph, replace=True)
