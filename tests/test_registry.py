"""The head and backbone interfaces: registries (names -> classes) used by config validation, construction
and checkpoint loading, and the capabilities each part declares instead of being probed."""

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy
from contextvla.backbones import BACKBONES, VISION_MEMORY, backbone_class
from contextvla.backbones.base import VLMBackbone
from contextvla.heads import HEADS, head_class
from contextvla.heads.base import NO_FLOW, ActionHead
from helpers import fixed_noise, random_batch

IDENTITY = {"observation.state": "identity", "action": "identity"}


def test_registries_name_every_part_and_its_declared_capabilities():
    assert HEADS.names() == ("flow", "fast", "dit") and BACKBONES.names() == ("paligemma", "qwen2_5_vl")
    caps = {name: (c.supports_rtc, c.uses_hold, c.batch_keys, c.reads_lm_head)
            for name, c in ((n, head_class(n)) for n in HEADS.names())}
    assert caps == {"flow": (True, False, (), False), "fast": (False, True, (), True),
                    "dit": (True, False, ("embodiment_id",), False)}
    assert head_class("flow").rtc_unsupported == NO_FLOW and "DCT" in head_class("fast").rtc_unsupported
    assert {n: (backbone_class(n).native_attention, backbone_class(n).supports_memory) for n in BACKBONES.names()} == {
        "paligemma": ("bidirectional", True), "qwen2_5_vl": ("causal", False)}
    assert BACKBONES.with_trait(VISION_MEMORY) == ("paligemma",)


def test_config_validation_asks_the_registries():
    with pytest.raises(ValueError, match=r"action_head='diffusion' is not one of \('flow', 'fast', 'dit'\)"):
        ContextVLAConfig.from_preset("tiny", action_head="diffusion")
    with pytest.raises(ValueError, match=r"backbone.family='llava' is not one of \('paligemma', 'qwen2_5_vl'\)"):
        ContextVLAConfig.from_preset("tiny", backbone={"family": "llava"})
    with pytest.raises(ValueError, match=r"mode='mem' needs a SigLIP vision tower \(backbone.family='paligemma'\)"):
        ContextVLAConfig.from_preset("qwen_tiny", mode="mem")


class ZeroHead(ActionHead):
    """A minimal out-of-tree head: the prefix's mean through one linear layer (no flow: no RTC)."""

    name = "zero"

    def __init__(self, cfg):
        super().__init__(cfg)
        self.proj = torch.nn.Linear(cfg.backbone.text.hidden_size, cfg.action_horizon * cfg.max_action_dim)

    def prompts(self, tasks, state):
        return list(tasks)

    def _out(self, prefix):
        h = prefix.hidden.mean(dim=1)
        return self.proj(h).view(h.shape[0], self.cfg.action_horizon, self.cfg.max_action_dim)

    def loss(self, backbone, prefix, state, actions, mask, noise=None, t=None, checkpoint=False, **head_inputs):
        return (((self._out(prefix) - actions) ** 2) * mask).mean()

    def predict(self, backbone, prefix, state, noise=None, **head_inputs):
        return self._out(prefix)


def test_a_registered_head_is_validated_built_saved_and_loaded(tmp_path):
    HEADS.register("zero", ZeroHead)
    try:
        cfg = ContextVLAConfig.from_preset("tiny", action_head="zero", normalization=IDENTITY)
        torch.manual_seed(0)
        policy = ContextVLAPolicy(cfg).eval()
        assert isinstance(policy.head, ZeroHead)
        batch = random_batch(cfg)
        loss, _ = policy(batch)
        assert loss.ndim == 0
        chunk = policy.predict_action_chunk(batch, noise=fixed_noise(cfg))
        assert chunk.shape == (2, cfg.action_horizon, cfg.action_dim)
        with pytest.raises(ValueError, match="real-time chunking .* not available for action_head='zero': "
                                             "the head has no flow to guide"):
            from contextvla.heads.rtc import RTCInputs

            policy.predict_action_chunk(batch, rtc=RTCInputs(torch.zeros(2, 3, cfg.action_dim), 1))
        policy.save_pretrained(tmp_path / "ckpt")
        loaded = ContextVLAPolicy.from_pretrained(tmp_path / "ckpt").eval()
        torch.testing.assert_close(loaded.predict_action_chunk(batch), chunk, rtol=0, atol=0)
    finally:
        HEADS.unregister("zero")
    with pytest.raises(ValueError, match="action_head='zero' is not one of"):
        ContextVLAConfig.from_preset("tiny", action_head="zero")


def test_registries_refuse_classes_that_do_not_fit():
    class Incomplete(ActionHead):  # no loss / predict
        name = "incomplete"

        def prompts(self, tasks, state):
            return list(tasks)

    with pytest.raises(TypeError, match="abstract"):
        Incomplete(ContextVLAConfig.from_preset("tiny"))
    HEADS.register("other", ZeroHead)  # registered under another name than the class declares
    try:
        with pytest.raises(TypeError, match=r"ZeroHead.name is 'zero'"):
            head_class("other")
    finally:
        HEADS.unregister("other")

    class NoMemory(backbone_class("paligemma")):  # the class says one thing, the registry another
        name = "nomem"
        supports_memory = False

    BACKBONES.register("nomem", NoMemory, traits=(VISION_MEMORY,))
    try:
        with pytest.raises(TypeError, match="supports_memory=False but the registry lists the trait"):
            backbone_class("nomem")
    finally:
        BACKBONES.unregister("nomem")
    with pytest.raises(TypeError, match="native_attention='sideways'"):
        type("Sideways", (VLMBackbone,), {"name": "sideways", "native_attention": "sideways"})


def test_no_capability_probe_on_a_head_or_backbone():
    """Capabilities are declared (ActionHead / VLMBackbone class attributes), never probed with hasattr/getattr."""
    import ast
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "src" / "contextvla"
    probes = []
    for path in src.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id in ("hasattr", "getattr") and node.args
                    and any(w in ast.unparse(node.args[0]) for w in ("head", "backbone", "bb"))):
                probes.append(f"{path.relative_to(src)}:{node.lineno}: {ast.unparse(node)}")
    assert not probes, probes
