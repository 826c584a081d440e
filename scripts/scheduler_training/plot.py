"""The loss plot of a training run: train and held-out Smooth L1 (risk + benefit, and each) per logged iteration,
as a PNG (matplotlib's Agg backend; Debian's python3-matplotlib). Written beside its target and renamed into
place, so a killed run leaves no partial image."""
import os
import tempfile

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def write_loss_plot(path, history, title):
    it = [h[0] for h in history]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    ax.plot(it, [h[1] + h[2] for h in history], label="train", color="tab:blue")
    ax.plot(it, [h[3] + h[4] for h in history], label="held-out", color="tab:orange")
    ax.plot(it, [h[2] for h in history], label="train benefit", color="tab:blue", linestyle=":")
    ax.plot(it, [h[4] for h in history], label="held-out benefit", color="tab:orange", linestyle=":")
    ax.plot(it, [h[1] for h in history], label="train risk", color="tab:blue", linestyle="--", alpha=0.6)
    ax.plot(it, [h[3] for h in history], label="held-out risk", color="tab:orange", linestyle="--", alpha=0.6)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("Smooth L1")
    ax.set_title(title, fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".png", dir=os.path.dirname(os.path.abspath(path)))
    os.close(fd)
    try:
        fig.savefig(tmp, format="png")
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp's 0600 is not what a plot needs
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
