"""On-disk policy checkpoint: W_base plus, after the first SECL round, the offline adapter.

    checkpoint/
      policy.json          policy config, tokenizer vocabulary, round
      base.safetensors     W_base (and the state normalisation buffers)
      offline/             Delta W_offline in PEFT's format (adapter_model.safetensors +
                           adapter_config.json); absent for the pretrained base policy

`load_deployed` returns W_base + Delta W_offline merged into a plain module (fast rollouts);
`load_for_training` returns the PEFT-wrapped model with the offline adapter frozen.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from safetensors.torch import load_file, save_file
from torch import nn

from sentinel import adapters
from sentinel.config import PolicyConfig
from sentinel.policy import SentinelPolicy
from sentinel.tokenizer import Tokenizer

META, BASE, OFFLINE = "policy.json", "base.safetensors", "offline"


def save_base(policy: SentinelPolicy, directory: str | Path, round_: int = 0) -> Path:
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    meta = {"policy": policy.cfg.model_dump(), "tokenizer": policy.tokenizer.to_dict(), "round": round_}
    (d / META).write_text(json.dumps(meta, indent=2))
    save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, str(d / BASE))
    return d


def read_meta(directory: str | Path) -> dict:
    path = Path(directory) / META
    if not path.exists():
        raise FileNotFoundError(f"not a policy checkpoint (no {META}): {directory}")
    return json.loads(path.read_text())


def load_base(directory: str | Path) -> SentinelPolicy:
    meta = read_meta(directory)
    policy = SentinelPolicy(PolicyConfig(**meta["policy"]), Tokenizer.from_dict(meta["tokenizer"]))
    policy.load_state_dict(load_file(str(Path(directory) / BASE)))
    return policy.eval()


def has_offline(directory: str | Path) -> bool:
    return (Path(directory) / OFFLINE / "adapter_config.json").exists()


def load_for_training(directory: str | Path) -> nn.Module:
    """W_base (frozen) with Delta W_offline loaded and frozen, or the bare base if none."""
    base = load_base(directory)
    for p in base.parameters():
        p.requires_grad_(False)
    if has_offline(directory):
        return adapters.load_adapter(base, Path(directory) / OFFLINE, "offline")
    return base


def load_deployed(directory: str | Path) -> SentinelPolicy:
    """W_deploy = W_base + Delta W_offline as one plain module, for inference."""
    model = load_for_training(directory)
    if isinstance(model, SentinelPolicy):
        return model
    return adapters.merge_into_base(model).eval()


def save_round(base_dir: str | Path, peft_model: nn.Module, directory: str | Path, round_: int) -> Path:
    """A new checkpoint: the same W_base, the fused offline adapter, the round number."""
    d = Path(directory)
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    shutil.copy2(Path(base_dir) / BASE, d / BASE)
    meta = read_meta(base_dir)
    meta["round"] = round_
    (d / META).write_text(json.dumps(meta, indent=2))
    adapters.save_adapter(peft_model, "offline", d / OFFLINE)
    return d


def save_adapter_dir(peft_model: nn.Module, name: str, directory: str | Path) -> Path:
    d = Path(directory)
    if d.exists():
        shutil.rmtree(d)
    adapters.save_adapter(peft_model, name, d)
    return d


def checkpoint_digest(directory: str | Path) -> str:
    """Content hash of a checkpoint (what the measure cache is keyed on)."""
    import hashlib

    read_meta(directory)  # fail loudly on a path that is not a checkpoint
    h = hashlib.sha256()
    for f in sorted(Path(directory).rglob("*")):
        if f.is_file():
            h.update(str(f.relative_to(directory)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]
