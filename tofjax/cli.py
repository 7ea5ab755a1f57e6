"""The `tofjax` command: one subcommand per job, each implemented in its own module.

Every target is a `main(argv: list[str]) -> int` that parses its own arguments, so the
subcommands stay independent and importing this file stays cheap (jax loads lazily). All
parse with `tofjax.commands.common.parse`: underscore flag names (hyphens accepted),
`tofjax CMD: error: ...` on one line, exit status 2 for a usage or input error, 1 for a check
that ran and failed. `tofjax CMD --help` lists a command's flags.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "parity": ("tofjax.commands.parity", "compare the converted model against a torch reference forward pass"),
    "make-data": ("tofjax.commands.make_data", "write a synthetic LASER-ToF-layout dataset"),
    "show-sample": ("tofjax.commands.show_sample", "render RGB | ToF | ToF&Visual | GT of one sample"),
    "gt": ("tofjax.commands.gt", "build reconstruction-based ground truth from a point-cloud map"),
    "train": ("tofjax.commands.train", "train a model from an ml_collections config"),
    "eval": ("tofjax.commands.eval", "evaluate a checkpoint under a protocol"),
    "sweep": ("tofjax.commands.sweep", "ablation rows x seeds: train, evaluate, one table (resumable)"),
    "predict": ("tofjax.commands.predict", "complete one RGB + sparse depth pair, or folders of them"),
    "convert": ("tofjax.commands.convert", "turn a reference torch checkpoint into an orbax checkpoint"),
    "export": ("tofjax.commands.export", "the network with its weights as StableHLO, ONNX or IREE"),
    "map": ("tofjax.commands.map", "occupancy map of a sequence with poses from ToF, GT or completed depth"),
    "bench": ("tofjax.commands.bench", "parameters, FLOPs, compile time, latency and memory"),
    "demo": ("tofjax.commands.demo", "synthetic data -> short training -> evaluation report"),
}


def _usage() -> str:
    lines = ["usage: tofjax COMMAND [ARGS...]", "", "commands:"]
    lines += [f"  {name:<12} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"tofjax: error: unknown command {name!r}\n{_usage()}", file=sys.stderr)
        return 2
    from tofjax import cpu_flags

    cpu_flags.apply()  # before any command imports jax (XLA reads its flags once)
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
