"""The LeRobot side of ``check_pi0_parity.py``: runs LeRobot 0.6.1's own pi0 and writes what it computes.

    .side/lerobot061/bin/python scripts/pi0_parity_reference.py OUT_DIR

Runs in the side environment (Python 3.12, lerobot 0.6.1; recipe in ``check_pi0_parity.py``),
never imports contextvla. Nothing in LeRobot is edited: two names are replaced in
``modeling_pi0``'s namespace to build pi0 at small dimensions (``get_gemma_config``, and the
PaliGemma constructor, to shrink the SigLIP config LeRobot hard-codes). LeRobot hard-codes 8
attention heads and the 257152-token vocabulary, so those stay.

Writes to OUT_DIR:

- ``ckpt/``: ``PI0Policy.save_pretrained`` (config.json, model.safetensors), LeRobot's own pre/post
  processors saved with ``save_pretrained`` (normalizer statistics in their safetensors state
  files), and a tiny BPE tokenizer in ``ckpt/tokenizer`` (with a ``<bos>`` template, like
  PaliGemma's) that the processor's ``TokenizerProcessorStep`` used.
- ``reference.safetensors``: the inputs (images in [0, 1], raw and normalized state / actions,
  token ids and masks from LeRobot's processor, noise, time) and LeRobot's outputs: fp32
  ``sample_actions`` and per-element training losses, end-to-end actions (preprocessor ->
  ``predict_action_chunk`` -> postprocessor, one camera at another size so ``resize_with_pad``
  runs), the same in bf16 after LeRobot's own ``to_bfloat16_for_selected_params``, and
  ``resize_with_pad_torch`` on images of several sizes.
- ``reference.json``: dimensions, tasks, the model's parameter dtypes under bf16, the parameter
  list of the real-dimension ``PI0Policy`` (built on the meta device), which tensor LeRobot's
  ``from_pretrained`` puts into ``embed_tokens``, and versions.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

# Small pi0: the shared attention needs the same heads / kv heads / head_dim / depth in both streams.
DIMS = dict(text_width=64, text_mlp=128, expert_width=32, expert_mlp=64, depth=4, heads=8, kv_heads=1,
            head_dim=16, vision_width=32, vision_mlp=64, vision_layers=2, vision_heads=4, patch=8, image=32)
CAMERAS = ("base_0_rgb", "left_wrist_0_rgb")
STATE_DIM, ACTION_DIM, HORIZON, BATCH = 6, 5, 10, 2
TASKS = ["pick up the red cube", "put it back"]
TOKENIZER_TASKS = TASKS + ["stack the blue block on the red one\n", "  open the drawer ", "place the cup_on the plate"]
RESIZE_SHAPES = [(24, 40), (40, 24), (17, 33), (64, 64), (50, 20), (32, 32)]
OTHER_SIZE = (24, 40)  # the second camera of the end-to-end batch arrives at this size


def small_lerobot(modeling_pi0):
    """Replace ``get_gemma_config`` and the PaliGemma constructor in ``modeling_pi0``'s namespace."""
    d = DIMS
    real_config = modeling_pi0.get_gemma_config
    real_paligemma = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma

    def get_gemma_config(variant: str):
        width, mlp = {"gemma_2b": (d["text_width"], d["text_mlp"]),
                      "gemma_300m": (d["expert_width"], d["expert_mlp"])}[variant]
        return modeling_pi0.GemmaConfig(width=width, depth=d["depth"], mlp_dim=mlp, num_heads=d["heads"],
                                        num_kv_heads=d["kv_heads"], head_dim=d["head_dim"])

    def paligemma(config):
        v = config.vision_config
        v.hidden_size, v.intermediate_size, v.num_hidden_layers = d["vision_width"], d["vision_mlp"], d["vision_layers"]
        v.num_attention_heads, v.patch_size, v.projection_dim = d["vision_heads"], d["patch"], d["text_width"]
        config.projection_dim = d["text_width"]
        config.text_config.num_image_tokens = (v.image_size // v.patch_size) ** 2
        return real_paligemma(config=config)

    modeling_pi0.get_gemma_config = get_gemma_config
    modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = paligemma
    return lambda: (setattr(modeling_pi0, "get_gemma_config", real_config),
                    setattr(modeling_pi0, "PaliGemmaForConditionalGenerationWithPiGemma", real_paligemma))


def draw_parameters(module: torch.nn.Module, seed: int) -> None:
    """Every parameter from a seeded normal whose scale keeps activations O(1).

    Matrices: std 1/sqrt(fan_in) (token embeddings too: Gemma scales them by sqrt(width)); SigLIP
    LayerNorm weights 1 + 0.1 N; Gemma RMSNorm weights (used as 1 + w) and biases 0.1 N.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in sorted(module.named_parameters()):
            x = torch.randn(p.shape, generator=g, dtype=torch.float32)
            if p.ndim >= 2:
                x = x / math.sqrt(p[0].numel())
            elif name.endswith(("layer_norm1.weight", "layer_norm2.weight", "post_layernorm.weight")):
                x = 1.0 + 0.1 * x
            else:
                x = 0.1 * x
            p.copy_(x)


def tiny_tokenizer(directory: Path):
    """A BPE tokenizer trained on the tasks, "\\n" included, with a "<bos> $A" template (as PaliGemma's)."""
    from tokenizers import Tokenizer, models, normalizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.normalizer = normalizers.Replace(" ", "\u2581")
    specials = ["<pad>", "<eos>", "<bos>", "<unk>"]
    tok.train_from_iterator([t + "\n" for t in TOKENIZER_TASKS] * 4,
                            trainers.BpeTrainer(vocab_size=120, special_tokens=specials, show_progress=False))
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A",
                                                       special_tokens=[("<bos>", tok.token_to_id("<bos>"))])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                                   unk_token="<unk>")
    fast.save_pretrained(directory)
    return fast


def pi0_config(PI0Config, FeatureType, PolicyFeature, image: int, dtype: str = "float32", **kw):
    feats = {f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, image, image))
             for c in CAMERAS}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    action = PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))
    return PI0Config(input_features=feats, output_features={"action": action},
                     image_resolution=(image, image), device="cpu", dtype=dtype, **kw)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(2)
    out = args.out
    (out / "ckpt").mkdir(parents=True, exist_ok=True)

    import lerobot
    import transformers
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.common.vla_utils import resize_with_pad_torch
    from lerobot.policies.pi0 import modeling_pi0, processor_pi0
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.processor import tokenizer_processor
    from safetensors.torch import save_file

    d, s = DIMS, args.seed
    restore = small_lerobot(modeling_pi0)
    cfg = pi0_config(PI0Config, FeatureType, PolicyFeature, d["image"], chunk_size=HORIZON, n_action_steps=HORIZON)
    policy = modeling_pi0.PI0Policy(cfg)
    draw_parameters(policy, s)
    policy.save_pretrained(out / "ckpt")

    # LeRobot's processors, saved beside the weights as a LeRobot checkpoint carries them; the
    # tokenizer step loads "google/paligemma-3b-pt-224" by name: it gets the tiny one instead.
    tok = tiny_tokenizer(out / "ckpt" / "tokenizer")
    g = torch.Generator().manual_seed(s + 1)
    stats = {}
    for feat, dim in (("observation.state", STATE_DIM), ("action", ACTION_DIM)):
        mean, std = torch.randn(dim, generator=g), 0.5 + torch.rand(dim, generator=g) * 1.5
        stats[feat] = {"mean": mean, "std": std, "min": mean - 3 * std, "max": mean + 3 * std,
                       "q01": mean - 2.3 * std, "q99": mean + 2.3 * std}

    class _Tiny:
        @staticmethod
        def from_pretrained(name, *a, **k):
            return tok

    real_auto, tokenizer_processor.AutoTokenizer = tokenizer_processor.AutoTokenizer, _Tiny
    try:
        pre, post = processor_pi0.make_pi0_pre_post_processors(cfg, dataset_stats=stats)
    finally:
        tokenizer_processor.AutoTokenizer = real_auto
    pre.save_pretrained(out / "ckpt")
    post.save_pretrained(out / "ckpt")

    # What a user of LeRobot gets: the policy as its own from_pretrained loads it.
    loaded = modeling_pi0.PI0Policy.from_pretrained(out / "ckpt", config=cfg).eval()
    sd, mem = loaded.state_dict(), policy.state_dict()
    lm = "model.paligemma_with_expert.paligemma."
    embed_is = ("embed_tokens" if torch.equal(sd[lm + "model.language_model.embed_tokens.weight"],
                                              mem[lm + "model.language_model.embed_tokens.weight"]) else "lm_head")
    same_as_saved = all(torch.equal(sd[k], mem[k]) for k in mem)
    policy = loaded

    # inputs
    h = w = d["image"]
    images = {c: torch.rand(BATCH, 3, h, w, generator=g) for c in CAMERAS}
    other = torch.rand(BATCH, 3, *OTHER_SIZE, generator=g)
    state_stats = stats["observation.state"]
    state = torch.randn(BATCH, STATE_DIM, generator=g) * state_stats["std"] + state_stats["mean"]
    actions = torch.randn(BATCH, HORIZON, ACTION_DIM, generator=g) * stats["action"]["std"] + stats["action"]["mean"]
    noise = torch.randn(BATCH, HORIZON, cfg.max_action_dim, generator=g)
    time = torch.tensor([0.3, 0.8])

    batch = {**{f"observation.images.{c}": images[c] for c in CAMERAS}, "observation.state": state, "action": actions,
             "task": list(TASKS)}
    processed = pre(batch)
    tokens, masks = processed["observation.language.tokens"], processed["observation.language.attention_mask"]
    state_n, actions_n = policy.prepare_state(processed), policy.prepare_action(processed)
    imgs, img_masks = policy._preprocess_images(processed)
    tok_all = pre({**batch, "task": list(TOKENIZER_TASKS)})
    res: dict[str, torch.Tensor] = {
        **{f"image.{c}": images[c] for c in CAMERAS}, "image_other_size": other, "state": state, "actions": actions,
        "noise": noise, "time": time, "tokens": tokens, "token_mask": masks, "state_normalized": state_n,
        "actions_normalized": actions_n, "all_tokens": tok_all["observation.language.tokens"],
        "all_token_mask": tok_all["observation.language.attention_mask"]}
    with torch.no_grad():
        res["actions_fp32"] = policy.model.sample_actions(imgs, img_masks, tokens, masks, state_n, noise=noise.clone())
        res["losses_fp32"] = policy.model.forward(imgs, img_masks, tokens, masks, state_n, actions_n, noise, time)
        e2e = pre({**batch, f"observation.images.{CAMERAS[1]}": other})
        res["actions_e2e"] = post(policy.predict_action_chunk(e2e, noise=noise.clone()))
        for i, shape in enumerate(RESIZE_SHAPES):  # channels-last in [0, 1], as PI0Policy hands it over
            x = torch.rand(BATCH, *shape, 3, generator=g)
            res[f"resize_in.{i}"], res[f"resize_out.{i}"] = x, resize_with_pad_torch(x, h, w)
        policy.model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
        bf16_dtypes = {k: str(v.dtype).replace("torch.", "") for k, v in policy.state_dict().items()}
        res["actions_bf16"] = policy.model.sample_actions(imgs, img_masks, tokens, masks, state_n, noise=noise.clone())
        res["losses_bf16"] = policy.model.forward(imgs, img_masks, tokens, masks, state_n, actions_n, noise,
                                                  time).float()
    save_file({k: v.contiguous() for k, v in res.items()}, str(out / "reference.safetensors"))

    # real dimensions on the meta device (PI0Policy's state dict is "model." + PI0Pytorch's)
    restore()
    real_cfg = pi0_config(PI0Config, FeatureType, PolicyFeature, 224)
    if set(policy.state_dict()) != {"model." + k for k in policy.model.state_dict()}:
        raise RuntimeError("PI0Policy's state dict is not 'model.' + PI0Pytorch's")
    with torch.device("meta"):
        real = modeling_pi0.PI0Pytorch(real_cfg)
    real_keys = {"model." + k: list(v.shape) for k, v in real.state_dict().items()}
    info = {
        "dims": d, "cameras": list(CAMERAS), "state_dim": STATE_DIM, "action_dim": ACTION_DIM, "horizon": HORIZON,
        "max_state_dim": cfg.max_state_dim, "max_action_dim": cfg.max_action_dim, "tasks": TASKS,
        "tokenizer_tasks": TOKENIZER_TASKS, "tokenizer_max_length": cfg.tokenizer_max_length,
        "resize_shapes": RESIZE_SHAPES, "other_size": list(OTHER_SIZE), "bf16_dtypes": bf16_dtypes,
        "real_keys": real_keys, "real_parameters": sum(math.prod(s) for s in real_keys.values()),
        "from_pretrained_embed_tokens_is": embed_is, "from_pretrained_equals_saved": same_as_saved,
        "versions": {"lerobot": getattr(lerobot, "__version__", "?"), "transformers": transformers.__version__,
                     "torch": torch.__version__, "python": sys.version.split()[0]},
    }
    (out / "reference.json").write_text(json.dumps(info, indent=1) + "\n")
    print(f"wrote {out}: lerobot {info['versions']['lerobot']}, {len(real_keys)} real-dims keys, "
          f"from_pretrained embed_tokens = {embed_is}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
