"""Released weights into a ``ContextVLAPolicy``: every checkpoint loader of the package, in one place.

- ``pi0.py``: pi0 checkpoints (LeRobot / openpi PyTorch layouts) and Hugging Face PaliGemma backbones
  (``load_pi0``, ``load_paligemma``; ``ContextVLAPolicy.from_pi0`` / ``from_paligemma`` call them), with
  the dtype rules and the load report;
- ``pi0_keys.py``: their key maps, layout detection, and where the normalization statistics and the
  tokenizer of such a checkpoint are found;
- ``qwen.py``: the official ContextVLA checkpoint (Qwen2.5-VL-3B + FAST) into the ``qwen2_5_vl``
  backbone (``backbone.pretrained`` on that family, ``backbones/qwen2_5_vl.py``).

Checkpoints that contextvla itself wrote (``ContextVLAPolicy.save_pretrained``, the trainer's) load with
``ContextVLAPolicy.from_pretrained`` (``policy.py``; LoRA adapter directories: ``adapters.py``).
Imports nothing itself (each module is imported where it is used).
"""
