"""What a pi0 user gets from LeRobot's / openpi's preprocessing: image fitting, prompt ids, eps styles.

The numbers LeRobot 0.6.1 itself computes are compared in ``scripts/check_pi0_parity.py``
(``tests/test_pi0_parity.py``, side environment); these tests pin the behaviour without it.
"""

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy
from contextvla.image_resize import resize_with_pad
from contextvla.normalize import Normalizer
from contextvla.text import HFTokenizer, tokenize_prompts
from helpers import fixed_noise, random_batch

NO_NORM = {"observation.state": "identity", "action": "identity"}


# ----------------------------------------------------------------------------------------------
# resize_with_pad
# ----------------------------------------------------------------------------------------------
def test_resize_with_pad_geometry():
    # a wide image: scaled by 32/48 to 16 x 32, centred with 8 black rows above and below
    img = torch.rand(2, 3, 24, 48)
    out = resize_with_pad(img, 32, 32)
    assert out.shape == (2, 3, 32, 32)
    assert out[:, :, :8].abs().max() == 0 and out[:, :, 24:].abs().max() == 0
    torch.testing.assert_close(out[:, :, 8:24], torch.nn.functional.interpolate(
        img, size=(16, 32), mode="bilinear", align_corners=False).clamp(0, 1))
    # a constant image stays constant inside its box; a tall one is padded left / right, the odd
    # remainder on the right
    tall = resize_with_pad(torch.full((1, 3, 40, 15), 0.5), 32, 32)  # ratio 1.25 -> 32 x 12: 10 left, 10 right
    assert torch.all(tall[..., 10:22] == 0.5) and tall[..., :10].abs().max() == 0 and tall[..., 22:].abs().max() == 0
    odd = resize_with_pad(torch.ones(1, 1, 30, 11), 32, 32)  # ratio 0.9375 -> 32 x 11: 10 left, 11 right
    assert torch.all(odd[..., 10:21] == 1) and odd[..., :10].abs().max() == 0 and odd[..., 21:].abs().max() == 0
    # already the right size: returned as is; upsampling keeps [0, 1]
    same = torch.rand(1, 3, 32, 32)
    assert resize_with_pad(same, 32, 32) is same
    up = resize_with_pad(torch.rand(1, 3, 8, 8), 32, 32)
    assert up.shape == (1, 3, 32, 32) and 0 <= float(up.min()) and float(up.max()) <= 1
    with pytest.raises(ValueError, match="float images"):
        resize_with_pad(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), 32, 32)


def test_image_resize_switch():
    batch = random_batch(ContextVLAConfig.from_preset("tiny"), batch_size=1)
    other = {**batch, **{k: torch.rand(1, batch[k].shape[1], 3, 24, 40)
                         for k in batch if k.startswith("observation.images.")}}
    # our presets keep the clear shape error
    cfg = ContextVLAConfig.from_preset("tiny", normalization=NO_NORM)
    assert cfg.image_resize == "off"
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg).eval()
    with pytest.raises(ValueError, match=r"expected shape \(B, T, C, H, W\) = \(1, 4, 3, 32, 32\), "
                       r"got \(1, 4, 3, 24, 40\) \(image_resize='pad' fits other sizes\)"):
        policy.prepare_observation(other)
    with pytest.raises(ValueError, match="image_resize='bicubic' is not one of"):
        cfg.replace(image_resize="bicubic")
    # "pad": the images are fitted, and give exactly what the fitted images give
    padded = ContextVLAPolicy(cfg.replace(image_resize="pad"))
    padded.load_state_dict(policy.state_dict())
    fitted = {**other, **{k: resize_with_pad(v.flatten(0, 1), 32, 32).reshape(v.shape[0], v.shape[1], 3, 32, 32)
                          for k, v in other.items() if k.startswith("observation.images.")}}
    noise = fixed_noise(cfg, batch_size=1)
    torch.testing.assert_close(padded.eval().predict_action_chunk(other, noise=noise),
                               policy.predict_action_chunk(fitted, noise=noise), rtol=0, atol=0)
    with pytest.raises(ValueError,
                       match=r"expected shape \(B, T, C, H, W\) = \(1, 4, 3, 32, 32\), got \(1, 4, 1, 24, 40\)$"):
        padded.prepare_observation({**other, "observation.images.front": torch.rand(1, 4, 1, 24, 40)})


# ----------------------------------------------------------------------------------------------
# prompts through a Hugging Face tokenizer: task + "\n" in one call, with its special tokens
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def merging_tokenizer(tmp_path_factory):
    """A tiny BPE tokenizer (built offline) that merges "e\\n" and adds <bos> like PaliGemma's."""
    from tokenizers import Tokenizer, models, normalizers, processors
    from transformers import PreTrainedTokenizerFast

    chars = ["\u2581", "c", "u", "b", "e", "\n", "p", "i", "k"]
    specials = ["<pad>", "<eos>", "<bos>", "<unk>"]
    vocab = {t: i for i, t in enumerate(specials + chars + ["cu", "cub", "e\n", "\u2581cub"])}
    merges = [("c", "u"), ("cu", "b"), ("e", "\n"), ("\u2581", "cub")]
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges, unk_token="<unk>"))
    tok.normalizer = normalizers.Replace(" ", "\u2581")
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    d = tmp_path_factory.mktemp("tok")
    PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                            unk_token="<unk>").save_pretrained(d)
    return str(d), vocab


def test_hf_prompt_is_one_call_on_task_plus_newline(merging_tokenizer):
    path, v = merging_tokenizer
    tok = HFTokenizer(path)
    # one call on "pick cube\n": the newline merges with the last letter; bos from the template
    want = [v["<bos>"], v["p"], v["i"], v["c"], v["k"], v["\u2581cub"], v["e\n"]]
    assert tok.prompt_ids("pick cube") == want
    assert tok.prompt_ids("pick cube\n") == want  # no second newline (LeRobot's Pi0NewLineProcessor)
    separate = [tok.bos_id] + tok.encode("pick cube") + tok.encode("\n")  # the old way: a different sequence
    assert separate != want and separate[-2:] == [v["e"], v["\n"]]
    assert tok.prompt_ids(" pick cube ")[:2] == [v["<bos>"], v["\u2581"]]  # not stripped, as LeRobot
    ids, valid = tokenize_prompts(tok, ["pick cube", "cube"], max_len=8)
    assert ids[0].tolist() == want and valid.sum(1).tolist() == [7, 3]  # padded to the longest prompt
    assert ids[1].tolist() == [v["<bos>"], v["cub"], v["e\n"]] + [tok.pad_id] * 4
    with pytest.raises(ValueError, match=r"task\[0\] is 7 tokens long .* max_text_len=6"):  # never truncated
        tokenize_prompts(tok, ["pick cube"], max_len=6)


# ----------------------------------------------------------------------------------------------
# normalization styles
# ----------------------------------------------------------------------------------------------
def test_normalization_styles():
    stats = {"observation.state": {"mean": [1.0, -2.0], "std": [0.5, 0.0], "q01": [-1.0, 3.0], "q99": [1.0, 3.0]}}
    x = torch.tensor([[2.0, -1.0]])
    for mode in ("mean_std", "quantile"):
        o = Normalizer({"observation.state": mode}, stats)
        lr = Normalizer({"observation.state": mode}, stats, style="lerobot")
        s = {k: torch.tensor(v) for k, v in stats["observation.state"].items()}
        if mode == "mean_std":  # openpi: eps 1e-6 both ways; LeRobot: eps 1e-8 in, plain std out
            want_o, want_lr = (x - s["mean"]) / (s["std"] + 1e-6), (x - s["mean"]) / (s["std"] + 1e-8)
            back_lr = x * s["std"] + s["mean"]
            back_o = x * (s["std"] + 1e-6) + s["mean"]
        else:  # openpi: q99 - q01 + 1e-6; LeRobot: q99 - q01, 1e-8 only where it is 0
            width = s["q99"] - s["q01"]
            want_o = 2 * (x - s["q01"]) / (width + 1e-6) - 1
            lr_width = torch.where(width == 0, torch.tensor(1e-8), width)
            want_lr = 2 * (x - s["q01"]) / lr_width - 1
            back_o, back_lr = (x + 1) / 2 * (width + 1e-6) + s["q01"], (x + 1) * lr_width / 2 + s["q01"]
        torch.testing.assert_close(o.normalize("observation.state", x), want_o, rtol=0, atol=0)
        torch.testing.assert_close(lr.normalize("observation.state", x), want_lr, rtol=0, atol=0)
        torch.testing.assert_close(o.unnormalize("observation.state", x), back_o, rtol=0, atol=0)
        torch.testing.assert_close(lr.unnormalize("observation.state", x), back_lr, rtol=0, atol=0)
    with pytest.raises(ValueError, match="normalization style 'jax' is not one of"):
        Normalizer({}, style="jax")
    with pytest.raises(ValueError, match="normalization_style='jax' is not one of"):
        ContextVLAConfig.from_preset("tiny", normalization_style="jax")
