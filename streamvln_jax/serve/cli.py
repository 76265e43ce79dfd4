"""Run the websocket policy server: many robots or Habitat workers share one batched StreamVLN agent.

    streamvln-jax serve --checkpoint ckpt/ --port 8000 --max-sessions 8 --config configs/tiny.yaml agent.pruning=none

The checkpoint folder holds model.yaml, params/ and the tokenizer; the agent settings come from --config and the
KEY=VALUE overrides (the model section always comes from the checkpoint). docs/protocol.md is the wire format,
docs/robot_integration.md and docs/habitat_evaluation.md say how to drive it.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="converted checkpoint folder (model.yaml, params/, tokenizer)")
    parser.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1; 0.0.0.0 for all)")
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 picks a free one)")
    parser.add_argument("--max-sessions", type=int, default=8,
                        help="rows of the batched agent state = concurrent sessions (default 8)")
    parser.add_argument("--batch-window-ms", type=float, default=5.0,
                        help="how long a step waits for other sessions' steps to share its model call "
                             "(default 5; 0 = one call per message)")
    parser.add_argument("--idle-timeout-s", type=float, default=300.0,
                        help="close sessions with no request for this long (default 300)")
    parser.add_argument("--max-queued-steps", type=int, default=8,
                        help="requests one session may have unanswered; a step beyond it is answered busy "
                             "(default 8)")
    parser.add_argument("--max-queued-mb", type=float, default=512.0,
                        help="MiB the queued frames of all sessions may hold; a step beyond it is answered busy "
                             "(default 512)")
    parser.add_argument("--config", help="YAML config for the agent settings (default: the built-in defaults)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. agent.pruning=none")
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    parser.add_argument("--mesh", action="store_true",
                        help="shard the agent over the devices by mesh.* (data x fsdp x tensor, as training: e.g. "
                             "mesh.tensor=2 mesh.fsdp=1); default: one device")


def load_agent(checkpoint: str, config_path, overrides, max_sessions: int, mesh: bool = False):
    """A StreamingAgent of B = max_sessions rows from a checkpoint folder and an agent config; with `mesh`,
    sharded over the devices by the config's mesh.* (agent.state.state_shardings)."""
    import dataclasses

    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.agent.lanes import with_default_lanes
    from streamvln_jax.config import load_config
    from streamvln_jax.errors import UserError
    from streamvln_jax.model.checkpoint import load_pretrained
    from streamvln_jax.text.tokenizer import load_tokenizer

    if max_sessions < 1:
        raise UserError(f"--max-sessions must be at least 1, got {max_sessions}")
    config = load_config(config_path, list(overrides or []))
    model_config, params = load_pretrained(checkpoint)
    config = dataclasses.replace(config, model=model_config)
    config = with_default_lanes(config, max_sessions)  # window starts in lanes unless agent.auto_lanes=false
    tokenizer = load_tokenizer(checkpoint)
    try:
        if mesh:
            from streamvln_jax.sharding import make_mesh

            return StreamingAgent(config, params, tokenizer, batch_size=max_sessions, mesh=make_mesh(config.mesh))
        return StreamingAgent(config, params, tokenizer, batch_size=max_sessions)
    except (TypeError, ValueError) as err:
        raise UserError(f"{config_path or 'config'}: {err}") from None


def warm_up(agent) -> None:
    """Compiles what a PolicyServer on `agent` will run (Batcher.warm_up), for callers that build it later."""
    from streamvln_jax.serve.batcher import Batcher
    from streamvln_jax.serve.sessions import SessionTable

    batcher = Batcher(agent, SessionTable(agent.batch_size), 0.0)
    batcher.warm_up()
    batcher.shutdown()


def run(args) -> int:
    import asyncio
    import logging
    import os

    from streamvln_jax.errors import UserError
    from streamvln_jax.serve.server import PolicyServer

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.batch_window_ms < 0 or args.idle_timeout_s <= 0 or args.max_queued_steps < 1 or args.max_queued_mb <= 0:
        raise UserError("--batch-window-ms must be >= 0, --idle-timeout-s > 0, --max-queued-steps >= 1 and "
                        "--max-queued-mb > 0")
    agent = load_agent(args.checkpoint, args.config, args.overrides, args.max_sessions, args.mesh)
    server = PolicyServer(agent, model_name=os.path.basename(os.path.normpath(args.checkpoint)),
                          batch_window_ms=args.batch_window_ms, idle_timeout_s=args.idle_timeout_s,
                          max_queued_steps=args.max_queued_steps, max_queued_mb=args.max_queued_mb)
    print("compiling the agent ...", flush=True)
    server.warm_up()

    def started(port: int) -> None:
        print(f"serving {args.checkpoint} on ws://{args.host}:{port} ({args.max_sessions} sessions, "
              f"batch window {args.batch_window_ms:g} ms)", flush=True)

    try:
        asyncio.run(server.serve(args.host, args.port, started))
    except OSError as err:
        raise UserError(f"cannot listen on {args.host}:{args.port}: {err}") from None
    return 0
