"""scikit-learn estimators over the batched fits: one probe on one 2-D problem.

``LinearProbe`` and ``MLPProbe`` follow the estimator API (``fit`` returns self, ``predict``,
``predict_proba``, ``score``, fitted attributes end in ``_``), so a probe drops into
``cross_val_score``, ``Pipeline``, ``clone``.

Example:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(200, 16)); y = (X[:, 0] > 0).astype(int)
    >>> LinearProbe().fit(X[:150], y[:150]).score(X[150:], y[150:]) > 0.9
    True
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.validation import check_is_fitted, validate_data

from affprobe.device import resolve_device
from probing.probes.linear import LinearStack, fit_linear_stack
from probing.probes.mlp import MLPStack, fit_mlp_stack
from probing.probes.settings import LinearSettings, MLPSettings

Tensor = torch.Tensor


def _to_tensor(X: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(X, dtype=np.float32))


class _ProbeBase(ClassifierMixin, BaseEstimator):
    """Shared scikit-learn plumbing: label encoding, validation, predict/predict_proba."""

    def _encode(self, X, y) -> tuple[np.ndarray, np.ndarray]:
        X, y = validate_data(self, X, y, dtype=(np.float64, np.float32))
        self.classes_, encoded = np.unique(y, return_inverse=True)
        if len(self.classes_) < 2:
            raise ValueError(f"need at least 2 classes to fit a probe, got {self.classes_}")
        return X, encoded

    def _stack_logits(self, X) -> Tensor:  # pragma: no cover - overridden
        raise NotImplementedError

    def decision_function(self, X) -> np.ndarray:
        """Logits ``[n, K]``."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=(np.float64, np.float32))
        return self._stack_logits(X)[0, 0].cpu().numpy()

    def predict_proba(self, X) -> np.ndarray:
        logits = torch.from_numpy(self.decision_function(X))
        return torch.softmax(logits.double(), -1).numpy()

    def predict(self, X) -> np.ndarray:
        best = self.decision_function(X).argmax(1)
        return self.classes_[best]


class LinearProbe(_ProbeBase):
    """Multinomial logistic regression ``softmax(W e + b)`` (Eq. 4) on standardised features.

    Same objective as ``make_pipeline(StandardScaler(), LogisticRegression(C=C))``.

    Attributes:
        classes_, mean_, scale_ (training statistics), coef_ ``[K, d]`` and intercept_ ``[K]``
        (standardised space), n_iter_, n_features_in_.
    """

    def __init__(
        self,
        C: float = LinearSettings.C,
        tol: float = LinearSettings.tol,
        max_iter: int = LinearSettings.max_iter,
        device: str = "cpu",
    ):
        self.C = C
        self.tol = tol
        self.max_iter = max_iter
        self.device = device

    def fit(self, X, y) -> LinearProbe:
        X, encoded = self._encode(X, y)
        dev = resolve_device(self.device)
        stack = fit_linear_stack(
            _to_tensor(X)[None].to(dev),
            torch.from_numpy(encoded).to(dev),
            torch.ones(1, len(encoded), dtype=torch.bool, device=dev),
            len(self.classes_),
            LinearSettings(C=self.C, tol=self.tol, max_iter=self.max_iter),
        )
        self.mean_ = stack.mean[0, 0].cpu().numpy()
        self.scale_ = stack.scale[0, 0].cpu().numpy()
        self.coef_ = stack.coef[0, 0].cpu().numpy()
        self.intercept_ = stack.intercept[0, 0].cpu().numpy()
        self.n_iter_ = int(stack.n_iter[0, 0])
        return self

    def _stack_logits(self, X) -> Tensor:
        stack = LinearStack(
            mean=torch.from_numpy(self.mean_)[None, None],
            scale=torch.from_numpy(self.scale_)[None, None],
            coef=torch.from_numpy(self.coef_)[None, None],
            intercept=torch.from_numpy(self.intercept_)[None, None],
            n_iter=torch.tensor([[self.n_iter_]]),
            converged=torch.tensor([[True]]),
        )
        return stack.decision_function(_to_tensor(X)[None])


class MLPProbe(_ProbeBase):
    """One hidden ReLU layer (512 units by default) on standardised features, trained by Adam.

    Loss, initialisation, Adam and the stopping rule follow
    ``MLPClassifier(hidden_layer_sizes=(512,))`` (see ``fit_mlp_stack``).

    Attributes:
        classes_, mean_, scale_, coefs_ (``[d, H]``, ``[H, K]``), intercepts_, n_iter_ (epochs),
        n_features_in_.
    """

    def __init__(
        self,
        hidden: int = MLPSettings.hidden,
        alpha: float = MLPSettings.alpha,
        lr: float = MLPSettings.lr,
        batch_size: int = MLPSettings.batch_size,
        max_epochs: int = MLPSettings.max_epochs,
        tol: float = MLPSettings.tol,
        n_iter_no_change: int = MLPSettings.n_iter_no_change,
        random_state: int | None = None,
        device: str = "cpu",
    ):
        self.hidden = hidden
        self.alpha = alpha
        self.lr = lr
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.tol = tol
        self.n_iter_no_change = n_iter_no_change
        self.random_state = random_state
        self.device = device

    def fit(self, X, y) -> MLPProbe:
        X, encoded = self._encode(X, y)
        dev = resolve_device(self.device)
        stack = fit_mlp_stack(
            _to_tensor(X)[None].to(dev),
            torch.from_numpy(encoded).to(dev),
            torch.ones(1, len(encoded), dtype=torch.bool, device=dev),
            len(self.classes_),
            MLPSettings(
                hidden=self.hidden,
                alpha=self.alpha,
                lr=self.lr,
                batch_size=self.batch_size,
                max_epochs=self.max_epochs,
                tol=self.tol,
                n_iter_no_change=self.n_iter_no_change,
            ),
            seeds=[0 if self.random_state is None else int(self.random_state)],
            layer_ids=[0],
        )
        self.mean_ = stack.mean[0, 0].cpu().numpy()
        self.scale_ = stack.scale[0, 0].cpu().numpy()
        self.coefs_ = [stack.w1[0, 0].cpu().numpy(), stack.w2[0, 0].cpu().numpy()]
        self.intercepts_ = [stack.b1[0, 0].cpu().numpy(), stack.b2[0, 0].cpu().numpy()]
        self.n_iter_ = int(stack.n_iter[0, 0])
        return self

    def _stack_logits(self, X) -> Tensor:
        stack = MLPStack(
            mean=torch.from_numpy(self.mean_)[None, None],
            scale=torch.from_numpy(self.scale_)[None, None],
            w1=torch.from_numpy(self.coefs_[0])[None, None],
            b1=torch.from_numpy(self.intercepts_[0])[None, None],
            w2=torch.from_numpy(self.coefs_[1])[None, None],
            b2=torch.from_numpy(self.intercepts_[1])[None, None],
            n_iter=torch.tensor([[self.n_iter_]]),
        )
        return stack.decision_function(_to_tensor(X)[None])
