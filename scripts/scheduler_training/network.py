"""The risk-benefit scheduler g_phi of DESIGN.md ("The AnyStep runtime", 2) and docs/fastwam.md ("Scheduler
graph"), with PyTorch's own module names, so that its state dict is scheduler.safetensors as the engine reads
it (docs/export-format.md): one token per feature group, Linear(group_dim -> width) + a learned group
embedding; a pre-LN nn.TransformerEncoderLayer stack (GELU (erf), LayerNorm eps 1e-5) over [context tokens ;
risk query ; B budget queries]; norm_out; sigmoid risk head on the risk query ([M]) and benefit head on each
budget query ([B, M]).

Training standardizes each feature (its training-set mean and standard deviation); export() folds that into the
group Linear, W' = W / std, b' = b - W' mean, so the engine takes the raw features the runtime computes.
"""
import torch
from torch import nn


class Scheduler(nn.Module):
    def __init__(self, groups, budgets, modalities, width, layers, heads, ffn, dropout=0.0):
        super().__init__()
        if width % heads:
            raise ValueError(f"scheduler width {width} is not divisible by its {heads} heads")
        self.group_names = [g for g, _ in groups]
        self.groups = nn.ModuleDict({g: nn.Linear(d, width) for g, d in groups})
        self.group_embedding = nn.Parameter(torch.randn(len(groups), width) * 0.02)
        self.risk_query = nn.Parameter(torch.randn(1, width) * 0.02)
        self.budget_queries = nn.Parameter(torch.randn(budgets, width) * 0.02)
        self.encoder = nn.Module()
        self.encoder.layers = nn.ModuleList([
            nn.TransformerEncoderLayer(d_model=width, nhead=heads, dim_feedforward=ffn, dropout=dropout, activation="gelu",
                                       norm_first=True, batch_first=True, layer_norm_eps=1e-5)
            for _ in range(layers)])
        self.norm_out = nn.LayerNorm(width, eps=1e-5)
        self.risk_head = nn.Linear(width, modalities)
        self.benefit_head = nn.Linear(width, modalities)
        self.dims = {"width": width, "layers": layers, "heads": heads, "ffn": ffn}

    def forward(self, features):
        """features {group: [N, dim]} -> (risk [N, M], benefit [N, B, M])."""
        tokens = torch.stack([self.groups[g](features[g]) + self.group_embedding[i] for i, g in enumerate(self.group_names)], dim=1)
        n = tokens.shape[0]
        x = torch.cat([tokens, self.risk_query.expand(n, -1, -1), self.budget_queries.expand(n, -1, -1)], dim=1)
        for layer in self.encoder.layers:
            x = layer(x)
        x = self.norm_out(x)
        g = len(self.group_names)
        return torch.sigmoid(self.risk_head(x[:, g])), torch.sigmoid(self.benefit_head(x[:, g + 1:]))


@torch.no_grad()
def export(model, mean, std):
    """The state dict the engine loads (float32), with the standardization (mean, std per group) folded into
    groups.<g>: y = W (f - mean) / std + b = (W / std) f + (b - (W / std) mean), computed in float64."""
    state = {k: v.detach().to(torch.float64).clone() for k, v in model.state_dict().items()}
    for g in model.group_names:
        w = state[f"groups.{g}.weight"] / std[g][None, :]
        state[f"groups.{g}.weight"] = w
        state[f"groups.{g}.bias"] = state[f"groups.{g}.bias"] - w @ mean[g]
    return {k: v.to(torch.float32).contiguous() for k, v in state.items()}
