"""One input module: the key names are defined once (``io_keys``) and the policy, the streaming wrapper and the
server run the same frame / task / state checks (``inputs``), with the same messages."""

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

from contextvla import ContextVLAPolicy
from contextvla.inference import StreamingPolicy
from contextvla.serve.mapping import ObservationError, ObservationMapping, convert_observation
from helpers import random_batch

SRC = Path(__file__).resolve().parents[1] / "src" / "contextvla"
KEY_LITERALS = {"observation.images.", "observation.images.{}", "observation.state", "_is_pad"}


def test_key_names_are_defined_once():
    """No module but io_keys binds a key name to a constant (sim/ keeps its own for now: its owner's)."""
    found = []
    for path in SRC.rglob("*.py"):
        rel = path.relative_to(SRC).as_posix()
        if rel in ("io_keys.py",) or rel.startswith("sim/"):
            continue
        for node in ast.parse(path.read_text()).body:
            if not isinstance(node, ast.Assign):
                continue
            values = node.value.elts if isinstance(node.value, ast.Tuple) else [node.value]
            if any(isinstance(v, ast.Constant) and v.value in KEY_LITERALS for v in values):
                found.append(f"{rel}:{node.lineno}")
    assert not found, found


def test_the_same_checks_and_messages_at_every_entry_point(tiny_config):
    torch.manual_seed(0)
    policy = ContextVLAPolicy(tiny_config.replace(num_frames=2)).eval()
    cfg = policy.config
    batch = random_batch(cfg, batch_size=1, with_actions=False)
    obs = {k: (v[:, -1] if k.startswith("observation.images.") else v) for k, v in batch.items()}
    stream = StreamingPolicy(policy)

    def message(fn):
        with pytest.raises(ValueError) as e:
            fn()
        return str(e.value)

    # a NaN state: the policy's own check, from the policy and from the streaming wrapper
    bad_state = {"observation.state": torch.full((1, cfg.state_dim), float("nan"))}
    assert message(lambda: policy.prepare_observation({**batch, **bad_state})) == \
        message(lambda: stream.select_action({**obs, **bad_state})) == "observation.state contains NaN or inf"
    # images out of [0, 1] and a task given as a bare string
    for fix in ({"observation.images.front": obs["observation.images.front"] * 255}, {"task": "pick"}):
        window = {k: (v[:, None].expand(-1, 2, -1, -1, -1) if k.startswith("observation.images.") else v)
                  for k, v in fix.items()}
        a, b = message(lambda: policy.prepare_observation({**batch, **window})), message(
            lambda: stream.select_action({**obs, **fix}))
        assert a.replace("batch", "observation") == b
    # frame padding: cameras disagree / the current frame is padded (the policy and a client with history)
    mapping = ObservationMapping.default(cfg.cameras)
    client = {f"observation/{c}": (batch[f"observation.images.{c}"][0].numpy() * 255).astype(np.uint8)
              for c in cfg.cameras}
    client.update({"observation/state": batch["observation.state"][0].numpy(), "prompt": "pick"})
    for front, wrist, expect in (([True, False], [False, False], "differs from"),
                                 ([False, True], [False, True], "the current (last) frame is marked as padding")):
        pads = {"observation.images.front_is_pad": torch.tensor([front]),
                "observation.images.wrist_is_pad": torch.tensor([wrist])}
        assert expect in message(lambda: policy.prepare_observation({**batch, **pads}))
        sent = {**client, "observation/front_is_pad": np.array(front), "observation/wrist_is_pad": np.array(wrist)}
        with pytest.raises(ObservationError, match=expect.replace("(", r"\(").replace(")", r"\)")):
            convert_observation(sent, mapping, image_size=cfg.image_size, state_dim=cfg.state_dim, frames=2)
