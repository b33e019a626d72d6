"""MLflow pyfunc flavour of a policy checkpoint, so a registered version loads with
`mlflow.pyfunc.load_model("models:/secl-policy@deployed")` and runs one policy call of
Algorithm 1 per row (monitor, think if needed, act).

Input: a DataFrame with columns `state` (32 floats per row), `instruction` (str) and optionally
`memory` (the thought memory text returned by the previous call; empty at an episode's start).
Output: a DataFrame with columns `actions` (chunk x 4 floats, flattened), `status`, `thought`
(the text generated on this call, empty on Normal) and `memory` (to pass to the next call).
Params: `seed` (int, default 0), the controller's sampling seed. `signature()` states all of it.

The logged model loads where this repository is not installed: it carries the packages its code
imports (`CODE_PACKAGES`, as MLflow `code_paths`) and names its pip requirements.
"""
from __future__ import annotations

from importlib import import_module, metadata
from pathlib import Path

import mlflow.pyfunc
import numpy as np
import pandas as pd
import torch

# What loading and predicting import: sentinel.pyfunc (the pickled model's class), .checkpoint,
# .policy, .adapters, .attention, .config, .tokenizer, .controller, and from envs .thoughts, and
# .ecgen, .experts, .families, .observation, .runtime (sentinel.config imports envs.ecgen). Not
# flows/, reports/, bench/ or tests/.
CODE_PACKAGES = ("sentinel", "envs")
# the third-party imports of that code, pinned to this environment's versions (inferring costs seconds)
REQUIREMENTS = ("torch", "peft", "safetensors", "pydantic", "numpy", "mlflow")


def code_paths() -> list[str]:
    """The package folders to log with the model (MLflow copies them without __pycache__)."""
    return [str(Path(import_module(p).__file__).parent) for p in CODE_PACKAGES]


def pip_requirements() -> list[str]:
    return [f"{p}=={metadata.version(p)}" for p in REQUIREMENTS]


def signature():
    """The model's input, output and params (the module docstring), as an MLflow ModelSignature."""
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, DataType, ParamSchema, ParamSpec, Schema
    from mlflow.types.schema import Array

    text = DataType.string
    # a state in double: float32 arrays widen to it safely, and so do JSON's (serving) or Python's floats;
    # predict casts it to float32. The actions come out as float32.
    return ModelSignature(
        inputs=Schema([ColSpec(Array(DataType.double), "state"), ColSpec(text, "instruction"),
                       ColSpec(text, "memory", required=False)]),
        outputs=Schema([ColSpec(Array(DataType.float), "actions"), ColSpec(text, "status"), ColSpec(text, "thought"),
                        ColSpec(text, "memory")]),
        params=ParamSchema([ParamSpec("seed", DataType.long, 0)]))


class SentinelPyfunc(mlflow.pyfunc.PythonModel):
    def load_context(self, context) -> None:
        from sentinel.checkpoint import load_deployed

        self.policy = load_deployed(context.artifacts["checkpoint"])

    def predict(self, context, model_input: pd.DataFrame, params=None) -> pd.DataFrame:
        from envs.thoughts import STATUSES, Memory, parse_thought
        from sentinel.config import RolloutConfig
        from sentinel.controller import SentinelController

        rollout = RolloutConfig()  # the loop's inference defaults (action integration)
        seed = int((params or {}).get("seed", 0))
        memories = model_input["memory"] if "memory" in model_input else [""] * len(model_input)
        rows = []
        for state, instruction, memory in zip(model_input["state"], model_input["instruction"], memories):
            ctl = SentinelController(self.policy, self.policy.cfg, str(instruction), flow_steps=rollout.flow_steps,
                                     solver=rollout.solver)
            ctl.reset(seed)
            ctl.memories = [Memory(**parse_thought(str(memory or "")))]
            with torch.inference_mode():
                chunk = ctl.call(torch.tensor(np.asarray(state, np.float32))[None])
            rows.append({"actions": chunk[0].flatten().numpy(), "status": STATUSES[ctl.step_status[0]],
                         "thought": ctl.log[-1].thought if ctl.log else "", "memory": ctl.step_memory[0]})
        return pd.DataFrame(rows)
