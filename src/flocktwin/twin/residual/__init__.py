"""The learned residual of the hybrid twin: the compiled kernel the model calls
(:mod:`.kernel`) and the numpy network that fills its parameter block (:mod:`.network`).
Training lives in :mod:`flocktwin.twin.training` (cloud side, PyTorch imported lazily);
nothing else here needs it."""

from flocktwin.twin.residual.kernel import CHANNELS, FEATURES, N_H, N_IN, N_OUT, has_residual
from flocktwin.twin.residual.network import ResidualNet, feature_rows, set_context

__all__ = ["CHANNELS", "FEATURES", "N_H", "N_IN", "N_OUT", "ResidualNet", "feature_rows", "has_residual", "set_context"]
