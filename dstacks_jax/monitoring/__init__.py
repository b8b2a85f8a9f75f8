"""What a run shows while and after it trains: TensorBoard event files (tensorboardX), progress
bars on stderr (tqdm), learning-curve plots.

    from dstacks_jax.monitoring import Progress, SummaryWriter, plot_learning_curves, read_scalars
    with SummaryWriter("workdir/tensorboard") as tb:
        tb.scalars({"train/action/loss": 0.3}, step=100)
    read_scalars("workdir/tensorboard")   # {"train/action/loss": [(100, 0.3)]}
"""

from dstacks_jax.monitoring.progress import Progress
from dstacks_jax.monitoring.tensorboard import (EventFileError, SummaryWriter, event_files,
                                                read_events, read_scalars)


def __getattr__(name: str):
    # The plotting half imports matplotlib: load it only when asked for.
    if name in ("plot_learning_curves", "save_learning_curves", "loss_curves",
                "LEARNING_CURVES_FILE"):
        from dstacks_jax.monitoring import curves

        return getattr(curves, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["EventFileError", "LEARNING_CURVES_FILE", "Progress", "SummaryWriter", "event_files",
           "loss_curves", "plot_learning_curves", "read_events", "read_scalars",
           "save_learning_curves"]
