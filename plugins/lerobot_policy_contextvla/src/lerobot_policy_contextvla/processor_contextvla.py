"""``make_contextvla_pre_post_processors``: the policy's processors, made of LeRobot's own steps.

Pre: rename (``--rename_map``) -> add the batch dimension (one robot observation) -> device ->
normalize (``normalization_mapping``: state and action mean/std by default, images as they are,
with the dataset's statistics). Post: un-normalize the action -> CPU. LeRobot saves both with the
checkpoint (``policy_preprocessor.json`` / ``policy_postprocessor.json`` and the statistics in
their ``*_normalizer_processor.safetensors`` / ``*_unnormalizer_processor.safetensors``).

The instruction is tokenized inside the model, with the model's own tokenizer (``bytes``,
``words`` or a Hugging Face one): it raises on a prompt longer than ``max_text_len`` where
LeRobot's ``TokenizerProcessorStep`` would truncate it, and it is the same code
``contextvla train`` / ``eval`` / ``serve`` run, so the two stacks see the same ids.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_contextvla import ContextVLAConfig


def make_contextvla_pre_post_processors(
    config: ContextVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
