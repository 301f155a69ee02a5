"""The probes' fixed hyper-parameters, beside the solvers that read them.

:class:`LinearSettings` is what :func:`probing.probes.linear.fit_linear_stack` takes,
:class:`MLPSettings` what :func:`probing.probes.mlp.fit_mlp_stack` takes. Light on purpose (no
torch): the stage configs (:mod:`probing.config`) nest them, and their fields declare the
``--linear-*`` and ``--mlp-*`` flags (``affprobe.config.option``).

Example:
    >>> MLPSettings().hidden, LinearSettings(C=0.5).validate().C
    (512, 0.5)
    >>> MLPSettings(hidden=0).validate()
    Traceback (most recent call last):
    ...
    ValueError: mlp hidden must be >= 1, got 0
    >>> MLPSettings(lr=float("nan")).validate()
    Traceback (most recent call last):
    ...
    ValueError: --mlp-lr: expected a finite number, got nan
"""

from __future__ import annotations

from dataclasses import dataclass

from affprobe.config import check_numbers, option
from probing.vocab import at_least


@dataclass
class LinearSettings:
    """The linear probe's fixed hyper-parameters (``LogisticRegression``'s meaning of C)."""

    C: float = option(
        1.0, flag="c", metavar="C", help="inverse L2 strength, as LogisticRegression's C"
    )
    tol: float = option(
        3e-5, metavar="TOL", help="a problem stops when its max |gradient| is below this",
        interval="(0, inf)",
    )
    max_iter: int = option(1000, metavar="N", help="L-BFGS iterations at most (per phase)",
                           interval="[1, inf)")
    bf16_warmup: bool | None = option(
        None,
        help="solve first with bfloat16 products, then polish in float32 (same optimum); "
        "default: where bfloat16 is fast (probing.probes.bf16_is_fast)",
    )

    def validate(self, prefix: str = "linear-") -> LinearSettings:
        """Raise ``ValueError`` naming the first setting out of range or not finite (its flag,
        ``--<prefix><name>``); else ``self``."""
        check_numbers(self, prefix)
        at_least("linear C", self.C, 0, strict=True)
        return self


@dataclass
class MLPSettings:
    """The MLP probe's fixed hyper-parameters (``MLPClassifier``'s defaults)."""

    hidden: int = option(512, metavar="N", help="hidden ReLU units")
    alpha: float = option(1e-4, metavar="ALPHA", help="L2 penalty, as MLPClassifier's alpha",
                          interval="[0, inf)")
    lr: float = option(1e-3, metavar="LR", help="Adam's learning rate", interval="(0, 10]")
    batch_size: int = option(200, metavar="N", help="training rows per Adam step",
                             interval="[1, inf)")
    max_epochs: int = option(200, metavar="N", help="epochs at most", interval="[1, inf)")
    tol: float = option(
        1e-4, metavar="TOL", help="an epoch counts as an improvement when the loss drops by this",
        interval="[0, inf)",
    )
    n_iter_no_change: int = option(
        10, flag="patience", metavar="N",
        help="stop after more epochs than this without improvement", interval="[1, inf)",
    )

    def validate(self, prefix: str = "mlp-") -> MLPSettings:
        """Raise ``ValueError`` naming the first setting out of range or not finite (its flag,
        ``--<prefix><name>``); else ``self``."""
        check_numbers(self, prefix)
        at_least("mlp hidden", self.hidden, 1)
        return self
