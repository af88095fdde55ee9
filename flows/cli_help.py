"""``${semrecon_step_graph:}`` in ``semrecon run --help`` (``conf/hydra/help/semrecon.yaml``): the step
table of ``flows.pipeline``, as text. Registered when ``flows.cli`` is imported; the table (and the
step modules it imports) is read only when the help is printed.
"""

from omegaconf import OmegaConf


def step_graph() -> str:
    from flows.pipeline import describe

    return "\n".join(describe())


OmegaConf.register_new_resolver("semrecon_step_graph", step_graph, replace=True)
