"""MLflow pyfunc flavour of a policy checkpoint, so a registered version loads with
`mlflow.pyfunc.load_model("models:/secl-policy@deployed")` and predicts action chunks.

Input: a DataFrame with columns `state` (32 floats per row) and `instruction` (str).
Output: a DataFrame with column `actions` (chunk x 4 floats per row, flattened).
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
        state = torch.tensor(np.stack(model_input["state"].to_numpy()), dtype=torch.float32)
        instr = self.policy.tokenizer.batch(list(model_input["instruction"]))
        gen = torch.Generator().manual_seed(int((params or {}).get("seed", 0)))
        chunk = self.policy.sample(state, instr, gen)
        return pd.DataFrame({"actions": list(chunk.flatten(1).numpy())})
