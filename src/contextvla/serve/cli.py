"""``contextvla serve``: serve a checkpoint over websockets with the openpi protocol.

    contextvla serve --checkpoint outputs/run/checkpoint            # ws://127.0.0.1:8000
    contextvla serve --checkpoint DIR --host 0.0.0.0 --api-key-env ROBOT_KEY --mapping mapping.json

Clients: ``openpi_client.websocket_client_policy.WebsocketClientPolicy(host, port, api_key=...)``;
send every control step's frame (server-side history), see ``contextvla.serve.server``.
"""

from __future__ import annotations

import argparse
import logging
import os


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="checkpoint directory (config.json, model.safetensors, stats.json)")
    src.add_argument("--preset", help="serve a RANDOMLY initialized policy of this preset (protocol smoke tests)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; 0.0.0.0 exposes it to the network: set an API key)")
    p.add_argument("--port", type=int, default=8000, help="port (0 = pick a free one; default 8000)")
    p.add_argument("--api-key", default=None,
                   help="require 'Authorization: Api-Key KEY' on connect (prefer --api-key-env: argv is visible)")
    p.add_argument("--api-key-env", default="CONTEXTVLA_API_KEY", metavar="VAR",
                   help="environment variable holding the API key when --api-key is not given "
                        "(default CONTEXTVLA_API_KEY)")
    p.add_argument("--max-message-mb", type=float, default=16.0,
                   help="largest accepted client message in MiB; larger ones close that connection (code 1009)")
    p.add_argument("--mapping", default=None, metavar="JSON",
                   help="observation key mapping file (see contextvla.serve.mapping); default: openpi + own keys")
    p.add_argument("--default-prompt", default=None, help="instruction to use when a message carries none")
    p.add_argument("--history", choices=("server", "client"), default="server",
                   help="server: one frame per message, history kept per connection (default); "
                        "client: the client sends the whole window (leading T axis + optional *_is_pad)")
    p.add_argument("--no-cache", action="store_true", help="disable the streaming KV cache (uncached inference)")
    p.add_argument("--prepare", choices=("auto", "inline", "background"), default="auto",
                   help="streaming cache: prepare the next call's past frames inline or in a worker thread "
                        "(auto: background on CUDA, inline on CPU)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed each episode's noise generator (reproducible chunks); default random")
    p.add_argument("--device", default=None, help="cpu / cuda / cuda:1 ... (default: cuda when available)")
    p.add_argument("--workers", type=int, default=4, help="inference threads shared by all connections (default 4)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op threads per inference (CPU: keep workers x threads <= cores)")
    p.add_argument("--max-connections", type=int, default=64, help="refuse more concurrent clients (HTTP 503)")
    p.add_argument("--error-format", choices=("text", "dict"), default="text",
                   help="text: errors as text frames (openpi-client raises RuntimeError; default); "
                        "dict: a msgpack {'error': ...} reply that infer() returns")
    p.add_argument("--batch-window-ms", type=float, default=None, metavar="MS",
                   help="batch the calls of several connections that arrive within MS milliseconds into one forward "
                        "(each robot keeps its own history and cache; off by default; serve/batching.py)")
    p.add_argument("--max-batch", type=int, default=16, help="most calls in one batched forward (default 16)")
    p.add_argument("--no-warmup", action="store_true", help="skip the dummy inference run before serving")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, args.log_level), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    log = logging.getLogger("contextvla.serve")
    import torch

    from ..config import ContextVLAConfig
    from ..policy import ContextVLAPolicy
    from .mapping import ObservationMapping
    from .server import PolicyServer

    if args.threads:
        torch.set_num_threads(args.threads)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.checkpoint:
        policy = ContextVLAPolicy.from_pretrained(args.checkpoint, map_location=device)
    else:
        log.warning("serving a randomly initialized %r policy: its actions are meaningless", args.preset)
        identity = {"observation.state": "identity", "action": "identity"}  # no statistics to normalize with
        cfg = ContextVLAConfig.from_preset(args.preset, normalization=identity)
        policy = ContextVLAPolicy(cfg, load_backbone_weights=False).to(device)
    cams = policy.config.cameras
    try:
        if args.mapping:
            mapping = ObservationMapping.from_json(args.mapping, cams)
            if args.default_prompt is not None:
                mapping.default_prompt = args.default_prompt
        else:
            mapping = ObservationMapping.default(cams, default_prompt=args.default_prompt)
    except ValueError as e:
        log.error("%s", e)
        return 2
    api_key = args.api_key or os.environ.get(args.api_key_env) or None
    max_bytes = int(args.max_message_mb * 2**20) if args.max_message_mb > 0 else None
    server = PolicyServer(policy, host=args.host, port=args.port, api_key=api_key, max_message_bytes=max_bytes,
                          mapping=mapping, history=args.history, seed=args.seed, use_cache=not args.no_cache,
                          workers=args.workers, error_format=args.error_format,
                          max_connections=args.max_connections,
                          background={"auto": None, "inline": False, "background": True}[args.prepare],
                          batch_window_ms=args.batch_window_ms, max_batch=args.max_batch)
    if not args.no_warmup:
        try:
            ms = server.warmup()
        except Exception as e:  # a policy that cannot run (missing stats, ...) fails here, not at the first client
            log.error("warm-up inference failed: %s: %s", type(e).__name__, e)
            return 1
        log.info("warm-up inference: %.1f ms", ms)
    server.serve_forever()
    return 0
