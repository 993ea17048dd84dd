"""`dexsac train | eval | compare`: flags generated from the settings dataclasses, one-line errors.

`dexsac train` has one flag per field of `TrainConfig` and of each algorithm's settings
(SACConfig, PPOConfig): flag name = field name with dashes, help = the field's docstring, so
a setting is written down once. `dexsac compare` has one flag per field of `CompareConfig`
and of the `TrainConfig` its runs share, and each algorithm's settings under the algorithm's
name: `--sac-learning-starts`, `--ppo-num-steps`. Mistakes the user can fix print a single
`dexsac: error: ...` line and exit with status 2.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import math
import sys
import textwrap
import types
import typing
import warnings
from pathlib import Path

ALGO_PREFIX = "algo:"  # argparse dest of algorithm settings, kept apart from TrainConfig's
COMPARE_ALGO_SEP = ":"  # `dexsac compare` dest of an algorithm setting: "<algo>:<field>"
LARGEST_INT = 2**62  # beyond any step count or size that could run


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line, like every other dexsac error."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"dexsac: error: {message} (see: {self.prog} --help)\n")


@functools.lru_cache(maxsize=None)  # parsing source is slow; a class's docstrings do not change
def field_docs(cls) -> dict[str, str]:
    """The docstring under each field of a dataclass (the CleanRL / tyro convention)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body
    for node, after in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _int(text: str) -> int:
    """An int that also reads 1e6 and 100_000, below LARGEST_INT in size."""
    value = float(text.replace("_", ""))
    if not value.is_integer() or abs(value) > LARGEST_INT:
        raise ValueError(text)
    return int(value)


def _float(text: str) -> float:
    """A finite float (nan and inf are nobody's setting)."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


_int.__name__, _float.__name__ = "int", "float"  # argparse names the type in its error message


def _key_value(text: str) -> tuple[str, typing.Any]:
    """KEY=VALUE with VALUE read as a JSON literal (numbers, true, lists, ...), else as text."""
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise ValueError(text)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


_key_value.__name__ = "KEY=VALUE"


class _StoreTuple(argparse.Action):
    """nargs="+" values as a tuple, the type of the dataclass default (so resume compares equal)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, tuple(values))


class _StoreDict(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, dict(values))


def _flag_kwargs(hint) -> dict:
    """argparse keyword arguments for a field's type: bool, int, float, str, Literal, Optional, tuple, dict."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(arg for arg in args if arg is not type(None))
        args = typing.get_args(hint)
    origin = typing.get_origin(hint)
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is typing.Literal:
        return {"choices": list(args), "type": type(args[0])}
    if origin is dict:
        return {"nargs": "+", "type": _key_value, "action": _StoreDict}
    if origin in (tuple, list):
        item = args[0] if args else str
        return {"nargs": "+", "type": {int: _int, float: _float}.get(item, item), "action": _StoreTuple}
    return {"type": {int: _int, float: _float}.get(hint, hint)}


def _add_fields(parser, cls, dest_prefix: str = "", skip=(), flag_prefix: str = "") -> list[str]:
    from dexsac.agents import ALGORITHMS

    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    added = []
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        kwargs = _flag_kwargs(hints[f.name])
        if f.name == "algo":
            kwargs["choices"] = list(ALGORITHMS)
        help_text = docs.get(f.name, "")
        if "default" not in help_text:
            help_text += f" (default: {default})"
        if kwargs.get("action") is not argparse.BooleanOptionalAction and "choices" not in kwargs:
            kwargs["metavar"] = "KEY=VALUE" if kwargs.get("action") is _StoreDict else f.name.upper()
        parser.add_argument(
            "--" + flag_prefix + f.name.replace("_", "-"),
            dest=dest_prefix + f.name,
            default=argparse.SUPPRESS,  # absent flags stay absent: --resume keeps the saved value
            help=help_text,
            **kwargs,
        )
        added.append(f.name)
    return added


def build_parser() -> argparse.ArgumentParser:
    from dexsac.agents import ALGORITHMS
    from dexsac.compare.runner import PER_RUN, CompareConfig
    from dexsac.config import TrainConfig

    parser = _Parser(prog="dexsac", description="Soft Actor-Critic for dexterous valve turning, headless.")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    train = commands.add_parser(
        "train", help="train an agent",
        description="Train an agent; writes config.json, metrics.csv, checkpoints/ and videos/ into --out.",
    )
    seen = set(_add_fields(train.add_argument_group("run"), TrainConfig))
    for name, (config_cls, _) in ALGORITHMS.items():
        # One flag per setting name: a name two algorithms share (lr) is one flag for both.
        seen.update(_add_fields(train.add_argument_group(f"{name} hyperparameters"), config_cls, ALGO_PREFIX, skip=seen))

    evaluate = commands.add_parser(
        "eval", help="evaluate a run's checkpoint",
        description="Evaluate a run's newest complete checkpoint with the deterministic policy; prints JSON.",
    )
    evaluate.add_argument("run_dir", metavar="DIR", help="run directory written by dexsac train")
    evaluate.add_argument("--episodes", type=_int, default=None, help="episodes (default: the run's eval_episodes)")
    evaluate.add_argument("--video", metavar="PATH", default=None, help="write an H.264 MP4 of the episodes")
    evaluate.add_argument("--json", metavar="PATH", default=None, help="also write the results to this JSON file")
    evaluate.add_argument("--checkpoint", metavar="PATH", default=None, help="checkpoint folder (default: newest)")
    evaluate.add_argument("--seed", type=_int, default=None, help="evaluation seed (default: the run's seed)")
    evaluate.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="torch device")
    evaluate.add_argument("--torch-threads", type=_int, default=1, help="torch CPU threads")
    robustness = evaluate.add_argument_group(
        "robustness report", "with either flag: evaluate on every setting of the grid, on held-out draws, and write "
        "DIR/robustness.json and DIR/robustness.png (success rate and final angle error against scale)")
    robustness.add_argument("--dynamics-scale", type=_float, nargs="+", metavar="S", default=None,
                            help="valve dynamics randomisation scales (0 nominal, 1 ROBEL's ranges; default: 0)")
    robustness.add_argument("--appearance-scale", type=_float, nargs="+", metavar="S", default=None,
                            help="appearance randomisation scales, for runs that observe pixels (default: 0)")

    compare = commands.add_parser(
        "compare", help="time to solve: train every algo x seed, compare steps, robot hours and wall-clock",
        description="Train each --algos x --seeds run into DIR/runs/<algo>-seed<k>/ (resuming unfinished ones), "
        "then write DIR/results.json, DIR/summary.md and DIR/curves.png. Algorithm settings take the "
        "algorithm's name as a prefix: --sac-learning-starts 1000, --ppo-num-steps 512.",
    )
    _add_fields(compare.add_argument_group("experiment"), CompareConfig, skip=("train",))
    _add_fields(compare.add_argument_group("every run"), TrainConfig, "train:", skip=PER_RUN)
    for name, (config_cls, _) in ALGORITHMS.items():
        group = compare.add_argument_group(f"{name} hyperparameters (--{name}-<setting>)")
        _add_fields(group, config_cls, f"{name}{COMPARE_ALGO_SEP}", flag_prefix=f"{name}-")
    return parser


def _train(args: argparse.Namespace) -> None:
    from dexsac.agents import ALGORITHMS
    from dexsac.config import TrainConfig
    from dexsac.train import resume_settings, train

    given = {key: value for key, value in vars(args).items() if key != "command"}
    algo_given = {key[len(ALGO_PREFIX) :]: value for key, value in given.items() if key.startswith(ALGO_PREFIX)}
    train_given = {key: value for key, value in given.items() if not key.startswith(ALGO_PREFIX)}
    algo = train_given.get("algo", TrainConfig.algo)
    config_cls = ALGORITHMS[algo][0]
    foreign = sorted(set(algo_given) - {f.name for f in dataclasses.fields(config_cls)})
    if foreign:
        flags = ", ".join("--" + name.replace("_", "-") for name in foreign)
        raise ValueError(f"{flags} not a setting of --algo {algo}")
    if train_given.get("resume"):
        cfg, algo_cfg = resume_settings(train_given, algo_given)
    else:
        cfg, algo_cfg = TrainConfig(**train_given), config_cls(**algo_given)
    run_dir = train(cfg, algo_cfg)
    print(outcome(run_dir, cfg.stop_at_success))
    print(f"run written to {run_dir}")


def outcome(run_dir, threshold: float | None) -> str:
    """One line on how the run ended: solved (at which step, after how much compute) or not, from metrics.csv."""
    from dexsac.rundir import read_metrics

    rows = read_metrics(run_dir)
    if not rows:
        return "no evaluation yet"

    def minutes(row) -> str:
        train, total = float(row["wall_time_s"]) / 60, float(row["wall_time_total_s"]) / 60
        return f"{train:.1f} min of training ({total:.1f} in all)"

    last = rows[-1]
    if last["eval_success_rate"] == "":
        step, score = int(last["step"]), float(last["eval_return"])
        return f"finished: eval return {score:.1f} at step {step:,}, after {minutes(last)}"
    target = 0.8 if threshold is None else threshold
    solved = next((r for r in rows if float(r["eval_success_rate"]) >= target), None)
    if solved is not None:
        rate = float(solved["eval_success_rate"])
        return f"SOLVED: success {rate:.2f} >= {target:g} at step {int(solved['step']):,}, after {minutes(solved)}"
    best = max(rows, key=lambda r: float(r["eval_success_rate"]))
    error = last.get("eval_final_angle_error") or ""
    angle = f", median final angle error {float(error):.2f} rad" if error else ""
    best_at = f"best {float(best['eval_success_rate']):.2f} at step {int(best['step']):,}{angle}"
    return f"NOT SOLVED: success stayed below {target:g} to step {int(last['step']):,} ({best_at}), after {minutes(last)}"


def _eval(args: argparse.Namespace) -> None:
    from dexsac.evaluate import evaluate_run

    common = {"episodes": args.episodes, "seed": args.seed, "checkpoint": args.checkpoint, "device": args.device,
              "torch_threads": args.torch_threads}
    if args.dynamics_scale is not None or args.appearance_scale is not None:
        from dexsac.robustness import evaluate_robustness

        if args.video:
            raise ValueError("--video films one setting; leave it out of a robustness report (--dynamics-scale, "
                             "--appearance-scale)")
        result = evaluate_robustness(args.run_dir, args.dynamics_scale, args.appearance_scale, **common)
        print(f"dexsac: wrote {Path(args.run_dir) / 'robustness.json'} and robustness.png", file=sys.stderr)
    else:
        result = evaluate_run(args.run_dir, video_path=args.video, **common)
    text = json.dumps(result, indent=2)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    print(text)


def _compare(args: argparse.Namespace) -> None:
    from dexsac.agents import ALGORITHMS
    from dexsac.compare.runner import CompareConfig, run_compare
    from dexsac.config import TrainConfig

    given = {key: value for key, value in vars(args).items() if key != "command"}
    train_given = {key.split(":", 1)[1]: given.pop(key) for key in list(given) if key.startswith("train:")}
    algo_given: dict[str, dict] = {}
    for key in [key for key in given if COMPARE_ALGO_SEP in key]:
        algo, name = key.split(COMPARE_ALGO_SEP, 1)
        algo_given.setdefault(algo, {})[name] = given.pop(key)
    cfg = CompareConfig(**given, train=TrainConfig(**train_given))
    cfg.validate()
    for algo, settings in algo_given.items():
        if algo not in cfg.algos:
            flags = ", ".join(f"--{algo}-" + name.replace("_", "-") for name in settings)
            raise ValueError(f"{flags} given, but {algo} is not in --algos {' '.join(cfg.algos)}")
    algo_configs = {algo: ALGORITHMS[algo][0](**algo_given.get(algo, {})) for algo in cfg.algos}
    out = run_compare(cfg, algo_configs)
    print((out / "summary.md").read_text())
    print(f"results written to {out}/results.json, summary.md and curves.png")


COMMANDS = {"train": _train, "eval": _eval, "compare": _compare}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `dexsac` console script."""
    import dexsac  # noqa: F401 - chooses the GL backend and registers the envs before anything renders
    from dexsac import allocator
    from dexsac.envs.rendering import RenderingUnavailableError
    from dexsac.errors import DexsacError

    allocator.keep_freed_memory()
    # make_env's render probe of an env that cannot render makes Gymnasium warn, in yellow, before
    # our one-line error says the same.
    warnings.filterwarnings("ignore", message=r".*initialised with render_mode=.* not in the possible render_modes")
    args = None
    try:
        args = build_parser().parse_args(argv)
        COMMANDS[args.command](args)
    except (ValueError, DexsacError, RenderingUnavailableError, FileNotFoundError) as exc:
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"dexsac: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        command = getattr(args, "command", None)
        hint = {
            "train": "the run continues from its newest checkpoint with --resume",
            "compare": "rerun the same command: finished runs are reused, the others resume",
        }.get(command, "nothing was lost")
        print(f"dexsac: interrupted ({hint})", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
