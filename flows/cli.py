"""The ``semrecon`` command line: ``semrecon run [overrides]``, ``semrecon score [overrides]``.

Each subcommand is a Hydra app over ``conf/``: overrides, ``--help``, ``-m`` sweeps and
``--cfg job`` work as in any Hydra program.
"""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from flows.config import CONF_DIR as _CONF
from flows import cli_help as _cli_help  # noqa: F401  (registers ${semrecon_step_graph:} for --help)

USAGE = """usage: semrecon COMMAND [OVERRIDES]

commands:
  run     one scene: frames -> poses -> TSDF mesh -> scores (cached steps); --help lists the groups
  score   score an external trajectory and/or mesh against a dataset's ground truth
  batch   every scene of a split (dataset.split, batch.scenes_file or batch.seeds): one table per batch
  train   train the 2D-3D network on synthetic scenes built by the cached flow (conf/train.yaml)
  store   `store verify [paths.store=...] [--remove]`: re-hash artifacts against their digests
"""


def _check(cfg: DictConfig, config_name: str, command: str) -> None:
    """The whole config validated before any work (``flows.validation``); on a problem, a short
    message naming each option on stderr and exit status 2, no traceback."""
    from hydra.core.hydra_config import HydraConfig

    from flows.validation import ConfigError, validate

    try:
        validate(cfg, config_name, list(HydraConfig.get().overrides.task))
    except ConfigError as e:
        print(e.report(command), file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def _spawn_prefect_api(cfg: DictConfig, output_dir: str) -> None:
    """Prefect's API server spawned before the heavy imports, not waited on: its ~7 CPU-s of
    start-up run on the other core while this process imports (``flows.prefect_api.
    spawn_ephemeral_server``). Prefect's logging is set up first, as the run does it."""
    from flows.cli_console import log_file, prefect_logs_to_file
    from flows.prefect_api import spawn_ephemeral_server

    prefect_logs_to_file(log_file(output_dir))
    spawn_ephemeral_server(cfg.runner.get("prefect_api_url"))


@hydra.main(version_base="1.3", config_path=_CONF, config_name="config")
def run_app(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from flows.cli_console import first_line, run_with_console

    out = HydraConfig.get().runtime.output_dir
    try:
        print(first_line(cfg, out), flush=True)  # before the checks and the heavy imports (torch, Open3D, Prefect)
    except Exception:  # noqa: BLE001  (a config the checks below refuse by name)
        pass
    _check(cfg, "config", "run")
    if cfg.runner.orchestrator == "prefect":
        _spawn_prefect_api(cfg, out)
    from flows.reconstruct import run_scene, summary_lines  # Open3D, zarr, numba: while the server starts

    metrics = run_with_console(cfg, out, run_scene)
    for line in summary_lines(metrics, out):
        print(line, flush=True)


@hydra.main(version_base="1.3", config_path=_CONF, config_name="score")
def score_app(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    _check(cfg, "score", "score")
    from flows.score_external import score_external

    out = HydraConfig.get().runtime.output_dir
    score_external(cfg, out)
    print(f"outputs: {out}", flush=True)


@hydra.main(version_base="1.3", config_path=_CONF, config_name="train")
def train_app(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    _check(cfg, "train", "train")
    from flows.train import run_training, summary_lines

    for line in summary_lines(run_training(cfg, HydraConfig.get().runtime.output_dir)):
        print(line, flush=True)


@hydra.main(version_base="1.3", config_path=_CONF, config_name="batch")
def batch_app(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    _check(cfg, "batch", "batch")
    from flows.batch import run_batch, summary_lines
    from flows.cli_console import run_with_console

    # A single run's console rules, per scene: step counter, Prefect's records in the log, short failures.
    result = run_with_console(cfg, HydraConfig.get().runtime.output_dir, lambda c, _: run_batch(c), command="batch")
    for line in summary_lines(result):
        print(line, flush=True)


COMMANDS = {"run": run_app, "score": score_app, "train": train_app, "batch": batch_app}
CONFIG_NAMES = {"run": "config", "score": "score", "train": "train", "batch": "batch"}


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return
    command, rest = argv[0], argv[1:]
    if command == "store":  # not a Hydra app: it reads no step config, only where the store is
        from flows.store_integrity import store_command

        raise SystemExit(store_command(rest))
    if command not in COMMANDS:
        print(f"semrecon: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
        raise SystemExit(2)
    multirun = [a for a in rest if a in ("-m", "--multirun")]
    overrides = [a for a in rest if a not in multirun]
    if multirun and not any(a.startswith("-") for a in overrides):  # a sweep: every member before the first
        from flows.validation import ConfigError, sweep_problems

        problems = sweep_problems(CONFIG_NAMES[command], overrides)
        if problems:
            print(ConfigError(problems).report(f"{command} -m"), file=sys.stderr, flush=True)
            raise SystemExit(2)
    sys.argv = [f"semrecon {command}", *rest]
    COMMANDS[command]()


if __name__ == "__main__":
    main()
