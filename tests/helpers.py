"""Small builders shared by tests."""

import contextlib

import torch


def random_batch(cfg, batch_size=2, seed=0, num_frames=None, with_actions=True):
    g = torch.Generator().manual_seed(seed)
    t = num_frames or cfg.num_frames
    h, w = cfg.image_size
    batch = {f"observation.images.{c}": torch.rand(batch_size, t, 3, h, w, generator=g) for c in cfg.cameras}
    batch["observation.state"] = torch.randn(batch_size, cfg.state_dim, generator=g)
    if with_actions:
        batch["action"] = torch.randn(batch_size, cfg.action_horizon, cfg.action_dim, generator=g)
    batch["task"] = ["pick up the red cube", "put it back"][:batch_size] + ["x"] * max(0, batch_size - 2)
    return batch


def fixed_noise(cfg, batch_size=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch_size, cfg.action_horizon, cfg.max_action_dim, generator=g)


def with_changed_frame(batch, cfg, frame):
    """A copy of ``batch`` whose frame ``frame`` (every camera) is replaced by fresh random pixels."""
    out = dict(batch)
    for cam in cfg.cameras:
        key = f"observation.images.{cam}"
        out[key] = batch[key].clone()
        out[key][:, frame] = torch.rand_like(out[key][:, frame])
    return out


def smooth_chunks(n, horizon=8, dim=3, seed=0):
    from contextvla.tokenizers.fast import smooth_action_chunks

    return smooth_action_chunks(n, horizon, dim, seed)


class InProcessTrain:
    """`contextvla train` run here, through the real command line (saves the interpreter and torch start-up)."""

    def __init__(self, cmd, log, env):
        assert cmd[1:4] == ["-m", "contextvla", "train"]
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            from contextvla.cli import main

            self.returncode = main(cmd[3:])

    def poll(self):
        return self.returncode

    def terminate(self):
        pass

    def wait(self):
        return self.returncode


def library_layer(block, config, index=0):
    """The transformers decoder layer holding a ``blocks.DecoderBlock``'s weights: the reference our
    blocks are checked against (``config``: the decoder's Hugging Face config)."""
    from transformers.models.gemma.modeling_gemma import GemmaDecoderLayer

    layer = GemmaDecoderLayer(config, index)
    layer.load_state_dict(block.state_dict())
    return layer.to(next(block.parameters()).dtype).eval()


def library_decoder(module, config):
    """A fresh copy of a Hugging Face decoder model (``module``'s class, e.g. GemmaModel) with its
    weights: its layers are the library's own, ``forward`` the library's (the reference)."""
    ref = type(module)(config)
    ref.load_state_dict(module.state_dict())
    return ref.to(next(module.parameters()).dtype).eval()
