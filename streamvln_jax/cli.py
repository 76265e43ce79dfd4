"""The `streamvln-jax` command. Each subcommand lives in its own module, imported only when used,
so `--help` is fast and a subcommand's heavy imports (JAX, torch) stay out of the others.

A subcommand module defines `add_arguments(parser)` and `run(args) -> int | None`.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from streamvln_jax.errors import UserError, run_command

# name -> (module, one-line help)
SUBCOMMANDS = {
    "quickstart": ("streamvln_jax.quickstart", "the whole job on the embedded simulator: data, training, evaluation"),
    "convert": ("streamvln_jax.convert.cli", "convert a PyTorch (safetensors) checkpoint to an orbax checkpoint"),
    "export": ("streamvln_jax.convert.export_cli", "export a checkpoint to the StreamVLN or transformers layout"),
    "make-tiny": ("streamvln_jax.convert.tiny", "write a tiny random checkpoint in a PyTorch layout (for trying things)"),
    "parity": ("streamvln_jax.convert.parity", "compare a converted checkpoint with transformers' PyTorch modules"),
    "train": ("streamvln_jax.train.cli", "train or fine-tune from a YAML config with key=value overrides"),
    "make-episodes": ("streamvln_jax.sim.cli", "generate GridWorld-CE scenes and R2R-CE / RxR-CE episode files"),
    "eval": ("streamvln_jax.eval.cli", "evaluate a policy on episodes (jitted rollouts on GridWorld-CE)"),
    "collect": ("streamvln_jax.collection.cli", "collect oracle or DAgger trajectories in the StreamVLN format"),
    "make-qa": ("streamvln_jax.eval.gridworld_qa", "write GridWorld-QA video QA (LLaVA-Video layout) from trajectories"),
    "serve": ("streamvln_jax.serve.cli", "run the websocket policy server"),
}


# Top-level modules of the `jax` extra: a missing one means a client-only install.
FULL_INSTALL_MODULES = {"jax", "jaxlib", "optax", "orbax", "grain", "transformers", "tokenizers",
                        "safetensors", "PIL", "yaml", "tqdm", "imageio", "matplotlib", "scipy", "tensorboardX", "av"}


def build_parser() -> tuple[argparse.ArgumentParser, dict, dict]:
    parser = argparse.ArgumentParser(
        prog="streamvln-jax",
        description="StreamVLN in JAX: convert, train, evaluate and serve streaming VLN agents.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules, parsers = {}, {}
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("streamvln_jax"):
                continue  # subcommand not part of this build
            raise
        p = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text).strip().splitlines()[0])
        module.add_arguments(p)
        modules[name], parsers[name] = module, p
    return parser, modules, parsers


def main(argv: list[str] | None = None) -> int:
    parser, modules, parsers = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in parsers:
        # the subcommand's own parser: key=value overrides anywhere among the options, its usage in errors
        args = parsers[argv[0]].parse_intermixed_args(argv[1:], argparse.Namespace(command=argv[0]))
    else:
        args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return run_command(lambda: _run(modules[args.command], args))


def _run(module, args: argparse.Namespace) -> int | None:
    try:
        return module.run(args)
    except ModuleNotFoundError as e:
        if e.name and e.name.split(".")[0] in FULL_INSTALL_MODULES:
            raise UserError(f"`streamvln-jax {args.command}` needs the full install ({e.name} is missing): "
                            "pip install 'streamvln-jax[jax]'") from None
        raise


if __name__ == "__main__":
    sys.exit(main())
