"""`python -m vidar <command> [hydra overrides]`: train, generate, eval, collect, convert, export, serve, list."""

from __future__ import annotations

import importlib.util
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from vidar.errors import VidarError

SUBMITIT = "hydra_plugins.hydra_submitit_launcher"  # conf/hydra/launcher/slurm.yaml extends its config

COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("vidar.commands.train:train", "train the video model and/or the inverse dynamics model"),
    "generate": ("vidar.commands.generate:generate", "imagine videos from a trained run's video model"),
    "eval": ("vidar.commands.evaluate:evaluate", "run a policy in the MuJoCo ALOHA simulator"),
    "collect": ("vidar.commands.collect:collect", "record scripted demonstrations in the simulator"),
    "convert": ("vidar.commands.convert:convert", "convert episodes between ACT HDF5 and LeRobot's dataset format"),
    "export": ("vidar.commands.export:export", "write a trained wan22 / hunyuan video model as a diffusers folder"),
    "serve": ("vidar.commands.serve:serve", "answer robots over websockets (openpi's protocol) with a policy"),
}

USAGE = """usage: python -m vidar <command> [key=value ...] [-m|--multirun] [--help]

commands:
{commands}
  list        registered plugins (backbones, IDMs, rerankers, policies, embodiments, episode generators)
              and where each comes from (python -m vidar list [{kinds}] [--check])

Hydra overrides choose plugins and settings, e.g. backbone=tiny_dit idm=resnet trainer.max_steps=10;
-m sweeps comma-separated values (idm.optim.lr=1e-3,1e-4). `python -m vidar <command> --help`
lists a command's config groups and values."""


def usage() -> str:
    lines = "\n".join(f"  {name:<10}  {text}" for name, (_, text) in COMMANDS.items())
    from vidar.registry import GROUPS

    return USAGE.format(commands=lines, kinds="|".join(GROUPS))


def fail(command: str, error: Exception) -> int:
    """Print a user-facing error on one line (no traceback); exit code 2."""
    print(f"vidar {command}: error: {error}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `python -m vidar` and the `vidar` script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    command, rest = args[0], args[1:]
    if command == "list":
        from vidar.commands.listing import list_command

        try:
            return list_command(rest)
        except VidarError as error:
            return fail(command, error)
    if command not in COMMANDS:
        print(f"vidar: unknown command '{command}'; choose one of: {', '.join([*COMMANDS, 'list'])}", file=sys.stderr)
        return 2
    try:
        check_plugin_choices(rest)
    except VidarError as error:
        return fail(command, error)
    return run_hydra(command, rest)


def check_plugin_choices(overrides: Sequence[str]) -> None:
    """Fail early, in one line, on `backbone=NAME` (idm=, reranker=) naming no registered plugin."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from vidar import paths, registry
    from vidar.errors import ConfigError, PluginError

    try:
        parsed = OverridesParser.create().parse_overrides([o for o in overrides if not o.startswith("-")])
    except Exception:
        return  # Hydra reports malformed overrides itself
    for override in parsed:
        kind = override.key_or_group
        if not override.is_sweep_override() and override.value() == {} and not override.is_delete():
            raise ConfigError(f"{kind}={{}} changes nothing (Hydra merges an empty map into the defaults); "
                              f"write {kind}=null to clear it")
        if override.package is not None:
            continue
        if kind not in registry.GROUPS:
            check_config_choice(kind, override)
            continue
        names = list(override.sweep_string_iterator()) if override.is_sweep_override() \
            else [override.get_value_element_as_str()]
        for name in names:
            entry = registry.get_entry(kind, name)
            folders = [paths.config_dir(), *registry.config_dirs()]
            if not any((folder / kind / f"{name}.yaml").is_file() for folder in folders):
                raise PluginError(
                    f"{kind} '{name}' from distribution '{entry.distribution}' ships no config "
                    f"conf/{kind}/{name}.yaml inside its package; add one (see docs/plugins.md)"
                )


def check_config_choice(group: str, override) -> None:
    """`policy=NAME` (any config group of vidar's own) naming no conf/<group>/NAME.yaml: one line listing them."""
    from vidar import paths, registry
    from vidar.errors import ConfigError

    folders = [folder / group for folder in (paths.config_dir(), *registry.config_dirs())]
    if "." in group or not any(folder.is_dir() for folder in folders):
        return
    values = list(override.sweep_string_iterator()) if override.is_sweep_override() else [override.value()]
    names = [n for v in values for n in (v if isinstance(v, list) else [v]) if isinstance(n, str)]
    choices = sorted({p.stem for folder in folders if folder.is_dir() for p in folder.glob("*.yaml")})
    if group.startswith("hydra/") and not set(names) <= set(choices):  # Hydra's and its plugins' own, too
        choices = sorted({*choices, *hydra_group_options(group)})
    for name in names:
        if name not in choices:
            raise ConfigError(f"unknown {group} '{name}'; choose one of: {', '.join(choices)}")
    if group == "hydra/launcher" and "slurm" in names and importlib.util.find_spec(SUBMITIT) is None:
        raise ConfigError('hydra/launcher=slurm needs hydra-submitit-launcher: pip install "vidar[slurm]"')


def hydra_group_options(group: str) -> list[str]:
    """The options Hydra itself knows for a group (e.g. hydra/launcher: basic, submitit_slurm ...)."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from vidar import paths

    with initialize_config_dir(config_dir=str(paths.config_dir()), version_base="1.3"):
        return GlobalHydra.instance().config_loader().get_group_options(group)


def run_hydra(command: str, overrides: Sequence[str]) -> int:
    """Compose conf/<command>.yaml with the overrides through Hydra (so -m and --help work) and run it."""
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import DictConfig

    from vidar.paths import config_dir

    from vidar.registry import import_object

    task = import_object(COMMANDS[command][0])

    def hydra_task(cfg: DictConfig):
        run_dir = Path(HydraConfig.get().runtime.output_dir)
        sys.argv = [saved[0], command, *overrides]  # Lightning's DDP launcher reruns this for the other ranks
        try:
            return task(cfg, run_dir)
        except VidarError as error:
            sys.exit(fail(command, error))

    warnings.filterwarnings("ignore", message=".*LeafSpec.*")  # Lightning's own deprecation noise
    saved = sys.argv
    sys.argv = [f"vidar {command}", *overrides]
    try:
        hydra.main(config_path=str(config_dir()), config_name=command, version_base="1.3")(hydra_task)()
    finally:
        sys.argv = saved
    return 0
