"""MLflow pyfunc flavour of a policy checkpoint, so a registered version loads with
`mlflow.pyfunc.load_model("models:/secl-policy@deployed")` and runs one policy call of
Algorithm 1 per row (monitor, think if needed, act).

Input: a DataFrame with columns `state` (32 floats per row), `instruction` (str) and optionally
`memory` (the thought memory text returned by the previous call; empty at an episode's start).
Output: a DataFrame with columns `actions` (chunk x 4 floats, flattened), `status`, `thought`
(the text generated on this call, empty on Normal) and `memory` (to pass to the next call).
"""
from __future__ import annotations

import mlflow.pyfunc
import numpy as np
import pandas as pd
import torch


class SentinelPyfunc(mlflow.pyfunc.PythonModel):
    def load_context(self, context) -> None:
        from sentinel.checkpoint import load_deployed

        self.policy = load_deployed(context.artifacts["checkpoint"])

    def predict(self, context, model_input: pd.DataFrame, params=None) -> pd.DataFrame:
        from envs.thoughts import STATUSES, Memory, parse_thought
        from sentinel.controller import SentinelController

        seed = int((params or {}).get("seed", 0))
        memories = model_input["memory"] if "memory" in model_input else [""] * len(model_input)
        rows = []
        for state, instruction, memory in zip(model_input["state"], model_input["instruction"], memories):
            ctl = SentinelController(self.policy, self.policy.cfg, str(instruction))
            ctl.reset(seed)
            ctl.memories = [Memory(**parse_thought(str(memory or "")))]
            with torch.inference_mode():
                chunk = ctl.call(torch.tensor(np.asarray(state, np.float32))[None])
            rows.append({"actions": chunk[0].flatten().numpy(), "status": STATUSES[ctl.step_status[0]],
                         "thought": ctl.log[-1].thought if ctl.log else "", "memory": ctl.step_memory[0]})
        return pd.DataFrame(rows)
