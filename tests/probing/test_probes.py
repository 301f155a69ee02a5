"""Probes against scikit-learn: same objective, same solutions, same accuracies; estimator API."""

import warnings

import numpy as np
import pytest
import torch
from sklearn.base import clone
from sklearn.exceptions import ConvergenceWarning, NotFittedError
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import cross_val_score
from sklearn.neural_network import MLPClassifier
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

from probing.probes import LinearProbe, MLPProbe, fit_linear_stack, fit_mlp_stack, linear
from probing.probes.mlp import _adam_steps
from probing.probes.settings import LinearSettings, MLPSettings

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def planted(n=420, d=12, k=4, strength=1.2, seed=0):
    """Gaussian classes with large per-feature offsets and scales (standardisation matters)."""
    rng = np.random.default_rng(seed)
    y = rng.integers(0, k, n)
    X = rng.normal(size=(n, d)) + strength * rng.normal(size=(k, d))[y]
    X = X * rng.uniform(0.01, 100, d) + rng.uniform(-1e3, 1e3, d)
    return X, y


def sklearn_linear(X, y, C=1.0):
    return make_pipeline(StandardScaler(), LogisticRegression(C=C, tol=1e-10, max_iter=10000)).fit(
        X, y
    )


@pytest.mark.parametrize("C", [1.0, 0.05])
def test_linear_probe_solves_sklearns_objective(C):
    X, y = planted()
    ours = LinearProbe(C=C, tol=1e-6).fit(X[:300], y[:300])
    ref = sklearn_linear(X[:300], y[:300], C)
    lr = ref[-1]
    # Same training statistics, coefficients and intercepts (multinomial, L2 on W only).
    np.testing.assert_allclose(ours.mean_, ref[0].mean_, rtol=1e-6)  # float32 input
    np.testing.assert_allclose(ours.scale_, ref[0].scale_, rtol=1e-6)
    scale = np.abs(lr.coef_).max()
    assert np.abs(ours.coef_ - lr.coef_).max() < 2e-3 * scale
    # Intercepts are identified up to a constant shift (softmax); compare centred.
    centred = lambda b: b - b.mean()  # noqa: E731
    assert np.abs(centred(ours.intercept_) - centred(lr.intercept_)).max() < 2e-3 * scale
    np.testing.assert_allclose(ours.predict_proba(X[300:]), ref.predict_proba(X[300:]), atol=2e-3)
    assert (ours.predict(X[300:]) == ref.predict(X[300:])).mean() >= 0.99


def objective_and_gradient(Z, y, W, b, C=1.0):
    """``LogisticRegression``'s objective on z-scores ``Z`` and its max |gradient|, in float64."""
    n, K = len(y), W.shape[0]
    z = Z @ W.T + b
    z -= z.max(1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(1, keepdims=True)
    residual = p - np.eye(K)[y]
    f = -np.log(p[np.arange(n), y]).mean() + (W**2).sum() / (2 * C * n)
    gradient = np.concatenate([(residual.T @ Z / n + W / (C * n)).ravel(), residual.mean(0)])
    return f, np.abs(gradient).max()


@pytest.mark.slow
@pytest.mark.parametrize("bf16_warmup", [False, True])
def test_batched_linear_equals_separate_fits(bf16_warmup):
    """Every (layer, seed) problem of a stack is the problem fitted alone, on either path."""
    rng = np.random.default_rng(1)
    # float32 states, as a store holds them (the reference solves on the same rounded values)
    X = np.stack([planted(seed=s)[0] for s in range(3)]).astype(np.float32).astype(np.float64)
    y = planted()[1]
    train = rng.random((2, X.shape[1])) < 0.7  # [S=2, N], different rows per seed
    tol = 1e-5
    stack = fit_linear_stack(
        torch.from_numpy(X).float(),
        torch.from_numpy(y),
        torch.from_numpy(train),
        4,
        LinearSettings(tol=tol, bf16_warmup=bf16_warmup),
    )
    assert bool(stack.converged.all())
    for layer in range(3):
        for seed in range(2):
            alone = sklearn_linear(X[layer][train[seed]], y[train[seed]])
            Z, yy = alone[0].transform(X[layer][train[seed]]), y[train[seed]]
            lr = alone[-1]
            coef, intercept = stack.coef[layer, seed].double(), stack.intercept[layer, seed]
            f, grad = objective_and_gradient(Z, yy, coef.numpy(), intercept.double().numpy())
            f_ref, _ = objective_and_gradient(Z, yy, lr.coef_, lr.intercept_)
            # Stopped at max |gradient| <= tol as the solver measures it (with float32 products;
            # the float64 gradient may be slightly larger). Then the objective is within about
            # |g|^2 / (2 lambda) ~ 1e-7 of the optimum and the coefficients within
            # |g| / lambda ~ 1e-2 of the scale (lambda = 1 / n_train).
            assert grad <= 1.2 * tol
            assert 0 <= f - f_ref + 1e-12 and f - f_ref < 1e-7
            assert np.abs(coef.numpy() - lr.coef_).max() < 1e-2 * np.abs(lr.coef_).max()
    # The logits kept from the final float32 evaluation are those of the fitted coefficients.
    raw = stack.decision_function(torch.from_numpy(X).float())
    assert raw.shape == stack.logits.shape == (3, 2, X.shape[1], 4)
    torch.testing.assert_close(stack.logits, raw, rtol=0, atol=1e-4 * float(raw.abs().max()))
    assert bool((stack.logits.argmax(-1) == raw.argmax(-1)).all())


def test_curvature_is_the_second_derivative_along_a_direction():
    """``p^T H p`` of the cross-entropy against a central finite difference (float64)."""
    rng = np.random.default_rng(4)
    G, S, K, N = 2, 3, 5, 40
    z, zp = (torch.from_numpy(rng.normal(size=(G, S, K, N)) * 3) for _ in range(2))
    y = torch.from_numpy(rng.integers(0, K, (S, N)))
    weight = torch.from_numpy(rng.random((S, 1, N)))
    onehot = torch.nn.functional.one_hot(y, K).double().transpose(1, 2)
    obj = linear.LinearObjective(torch.zeros(G, N, 8, dtype=torch.float64), onehot, weight, None)
    prob = torch.softmax(z, 2)
    h = 1e-4  # float64: truncation and rounding errors both about 1e-8 relative
    ce = obj.cross_entropy
    second = (ce(z + h * zp) - 2 * ce(z) + ce(z - h * zp)) / h**2
    torch.testing.assert_close(obj.curvature(prob, zp), second, rtol=1e-5, atol=0)


def anisotropic(n=400, d=160, k=4, rank=24, seed=0):
    """Classes in a few directions on top of a strong low-rank background (as LLM states)."""
    rng = np.random.default_rng(seed)
    y = rng.integers(0, k, n)
    background = (
        rng.normal(size=(n, rank)) * (20.0 / np.arange(1, rank + 1)) @ rng.normal(size=(rank, d))
    )
    X = background + rng.normal(size=(n, d)) + 0.8 * rng.normal(size=(k, d))[y]
    return X, y


def test_preconditioner_keeps_the_optimum_and_saves_iterations(monkeypatch):
    X, y = anisotropic()
    Xt = torch.from_numpy(np.stack([X, X[:, ::-1].copy()])).float()
    train = torch.from_numpy(np.random.default_rng(2).random((2, len(y))) < 0.7)
    fit = lambda: fit_linear_stack(  # noqa: E731
        Xt, torch.from_numpy(y), train, 4, LinearSettings(tol=1e-6, bf16_warmup=False)
    )
    with_basis = fit()
    monkeypatch.setattr(linear, "PRECONDITION_RANK", 0)
    plain = fit()
    scale = plain.coef.abs().max()
    assert (with_basis.coef - plain.coef).abs().max() < 1e-2 * scale
    # Deterministic iteration counts on CPU; a wrong preconditioner (e.g. inverted shrink) would
    # need more iterations, not fewer.
    assert with_basis.n_iter.sum() <= 0.75 * plain.n_iter.sum(), (with_basis.n_iter, plain.n_iter)


def test_a_later_seed_stops_as_near_the_optimum_as_the_first():
    """The solver works in the first seed's coordinates; a seed whose training rows are
    off-centre there (rows picked by a feature correlated with the leading directions) must
    still stop about as close to its optimum as when it is the first seed. Without each seed's
    centring in the preconditioner it stops about 3x further away (deterministic on CPU)."""
    X, y = anisotropic()
    A = np.random.default_rng(1).random(len(y)) < 0.7
    B = X[:, 3] > np.quantile(X[:, 3], 0.3)
    Xt, yt = torch.from_numpy(X).float()[None], torch.from_numpy(y)

    def fit(masks, tol):
        train = torch.from_numpy(np.stack(masks))
        return fit_linear_stack(Xt, yt, train, 4, LinearSettings(tol=tol, bf16_warmup=False))

    optimum = fit([B], 1e-9).coef[0, 0]
    for tol in (1e-3, 1e-4):
        first = (fit([B, A], tol).coef[0, 0] - optimum).abs().max()
        later = (fit([A, B], tol).coef[0, 1] - optimum).abs().max()
        assert later <= 1.5 * first, (tol, float(first), float(later))


def test_principal_basis_spans_the_leading_singular_vectors():
    """Against a full SVD (numpy) on a matrix with a spectral gap after the 32nd value."""
    rng = np.random.default_rng(3)
    r = linear.PRECONDITION_RANK
    U, _ = np.linalg.qr(rng.normal(size=(300, 300)))
    V, _ = np.linalg.qr(rng.normal(size=(200, 200)))
    s = np.concatenate([np.linspace(50, 20, r), np.linspace(2, 0.1, 200 - r)])
    A = (U[:, :200] * s) @ V.T
    basis, shrink = linear._principal_basis(torch.from_numpy(A).float()[None], 1e-3)
    assert basis.shape == (1, 200, r)
    torch.testing.assert_close(basis[0].T @ basis[0], torch.eye(r), atol=1e-4, rtol=0)
    cosines = np.linalg.svd(V[:, :r].T @ basis[0].double().numpy(), compute_uv=False)
    assert cosines.min() > 0.999  # the same subspace
    assert bool((shrink <= 0).all() and (shrink > -1).all())  # P shrinks, stays positive
    assert float(shrink[0, -1]) == 0.0 and bool((shrink[0, :-1] < 0).all())


def test_orthonormal_spans_the_columns_also_when_they_are_dependent():
    """Cholesky QR where it is well posed, Householder QR where it is not (rank 20 of 40)."""
    A = np.random.default_rng(5).normal(size=(2, 300, 40))
    A[1, :, 20:] = A[1, :, :20] @ np.random.default_rng(6).normal(size=(20, 20))
    Q = linear._orthonormal(torch.from_numpy(A).float()).double().numpy()
    for q, a in zip(Q, A, strict=True):
        np.testing.assert_allclose(q.T @ q, np.eye(40), atol=1e-5)
        assert np.abs(a - q @ (q.T @ a)).max() < 1e-5 * np.abs(a).max()  # spans A's columns


def test_adam_steps_follow_mlpclassifiers_update():
    """sklearn's Adam (eps outside the bias correction) per problem, each with its own step
    count; a frozen problem keeps its parameters and moments exactly. Gradients and moments are
    so small that sqrt(v) is comparable to eps, where the two placements of eps differ."""
    rng = np.random.default_rng(7)
    shapes = [(2, 3, 6, 4), (2, 3, 4)]
    params = [torch.from_numpy(rng.normal(size=sh) * 1e-4).float() for sh in shapes]
    grads = [torch.from_numpy(rng.normal(size=sh) * 1e-8).float() for sh in shapes]
    moments = [
        torch.from_numpy(np.abs(rng.normal(size=sh)) * scale).float()
        for sh in shapes
        for scale in (1e-9, 1e-17)  # m, v
    ]
    steps = torch.tensor([[1.0, 3.0, 3.0], [7.0, 1.0, 2.0]])
    stepping = torch.tensor([[True, True, False], [True, True, True]])
    before = [t.clone() for t in (*params, *moments)]
    lr, b1, b2, eps = 1e-3, 0.9, 0.999, 1e-8
    _adam_steps(params, grads, moments, steps, stepping, lr, b1, b2, eps)
    for i, (p0, g) in enumerate(zip(before[:2], grads, strict=True)):
        m0, v0 = before[2 + 2 * i].double(), before[3 + 2 * i].double()
        g = g.double()
        m, v = b1 * m0 + (1 - b1) * g, b2 * v0 + (1 - b2) * g**2
        t = steps.double().view(2, 3, *([1] * (g.dim() - 2)))
        update = -lr * (1 - b2**t).sqrt() / (1 - b1**t) * m / (v.sqrt() + eps)
        on = stepping.view(t.shape)
        moved = params[i].double() - p0.double()  # small parameters: float32 resolves the update
        torch.testing.assert_close(moved, torch.where(on, update, 0.0), rtol=1e-3, atol=1e-9)
        torch.testing.assert_close(
            moments[2 * i].double(), torch.where(on, m, m0), rtol=1e-5, atol=0
        )
        assert torch.equal(params[i][0, 2], p0[0, 2])  # frozen: untouched, bit for bit


def test_training_statistics_ignore_test_rows():
    X, y = planted()
    train = np.zeros(len(y), bool)
    train[:300] = True
    stack = fit_linear_stack(
        torch.from_numpy(X[None]).float(), torch.from_numpy(y), torch.from_numpy(train[None]), 4
    )
    X_wild = X.copy()
    X_wild[300:] = X_wild[300:] * 1000 + 5e4  # only test rows change
    wild = fit_linear_stack(
        torch.from_numpy(X_wild[None]).float(),
        torch.from_numpy(y),
        torch.from_numpy(train[None]),
        4,
    )
    torch.testing.assert_close(stack.mean, wild.mean)
    torch.testing.assert_close(stack.scale, wild.scale)
    torch.testing.assert_close(stack.coef, wild.coef, atol=1e-5, rtol=1e-4)


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
@pytest.mark.slow
def test_mlp_matches_mlpclassifier_accuracy():
    """Same loss, init scheme, Adam and stopping rule: test accuracy within 1.5 points on average
    over 3 problems of different difficulty (2 seeds each)."""
    gaps = []
    for strength, seed in ((0.25, 0), (0.4, 1), (0.6, 2)):
        X, y = planted(n=700, d=16, k=5, strength=strength, seed=seed)
        Xs = StandardScaler().fit(X[:500]).transform(X)
        ours, ref = [], []
        for rs in (0, 1):
            ours.append(MLPProbe(random_state=rs).fit(X[:500], y[:500]).score(X[500:], y[500:]))
            with threadpool_limits(1):
                sk = MLPClassifier(hidden_layer_sizes=(512,), random_state=rs).fit(
                    Xs[:500], y[:500]
                )
            ref.append(sk.score(Xs[500:], y[500:]))
        gaps.append(abs(np.mean(ours) - np.mean(ref)))
    assert 100 * np.mean(gaps) <= 1.5, gaps


def test_mlp_probe_is_mlpclassifiers_fit_up_to_rounding():
    """MLPClassifier(random_state=seed)'s random draws (initial weights, then each epoch's batch
    order): after 20 epochs every weight agrees to 1e-3 of the largest (float32 against float32
    rounding, MKL against OpenBLAS), the epochs and the test predictions are the same. Other
    draws would give unrelated weights."""
    X, y = planted(n=700, d=16, k=5, strength=0.4, seed=1)
    Xs = StandardScaler().fit(X[:500]).transform(X).astype(np.float32)
    for rs in (0, 1):
        ours = MLPProbe(hidden=64, max_epochs=20, random_state=rs).fit(X[:500], y[:500])
        with threadpool_limits(1), warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            sk = MLPClassifier(hidden_layer_sizes=(64,), max_iter=20, random_state=rs).fit(
                Xs[:500], y[:500]
            )
        assert ours.n_iter_ == sk.n_iter_ == 20
        for a, b in zip(ours.coefs_ + ours.intercepts_, sk.coefs_ + sk.intercepts_, strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-3 * np.abs(b).max())
        assert (ours.predict(X[500:]) == sk.predict(Xs[500:])).mean() >= 0.99


def test_an_mlp_layer_is_the_same_alone_or_in_a_stack_and_seeds_differ():
    """A layer's probe is the same whether trained alone or next to other layers; seeds differ."""
    X, y = planted(n=300, d=8)
    X2 = np.stack([X, planted(n=300, d=8, seed=5)[0]])
    train = torch.ones(2, 300, dtype=torch.bool)
    settings = MLPSettings(hidden=32, max_epochs=5)
    both = fit_mlp_stack(
        torch.from_numpy(X2).float(),
        torch.from_numpy(y),
        train,
        4,
        settings,
        seeds=[7, 8],
        layer_ids=[3, 9],
    )
    alone = fit_mlp_stack(
        torch.from_numpy(X2[1:]).float(),
        torch.from_numpy(y),
        train[:1],
        4,
        settings,
        seeds=[7],
        layer_ids=[9],
    )
    torch.testing.assert_close(both.w1[1, 0], alone.w1[0, 0])
    assert not torch.allclose(both.w1[1, 0], both.w1[1, 1])


def test_estimators_follow_the_sklearn_api():
    X, y = planted(n=240)
    labels = np.array(["grasp", "cut", "scoop", "pound"])[y]
    probe = LinearProbe()
    with pytest.raises(NotFittedError):
        probe.predict(X)
    assert probe.fit(X, labels) is probe
    assert set(probe.predict(X)) <= set(labels)
    assert probe.predict_proba(X).shape == (240, 4)
    np.testing.assert_allclose(probe.predict_proba(X).sum(1), 1.0, rtol=1e-6)
    assert clone(probe).get_params() == probe.get_params()
    scores = cross_val_score(LinearProbe(C=0.5), X, y, cv=3)
    assert scores.shape == (3,) and scores.min() > 0.5
    mlp = MLPProbe(hidden=16, max_epochs=3, random_state=0).fit(X, labels)
    again = MLPProbe(hidden=16, max_epochs=3, random_state=0).fit(X, labels)
    np.testing.assert_array_equal(mlp.coefs_[0], again.coefs_[0])
    assert mlp.n_features_in_ == X.shape[1]


def test_bad_inputs_are_refused():
    X, y = planted(n=50)
    with pytest.raises(ValueError, match="at least 2 classes"):
        LinearProbe().fit(X, np.zeros(50, int))
    with pytest.raises(ValueError):
        LinearProbe().fit(np.where(np.eye(50, 12) > 0, np.nan, X), y)
    with pytest.raises(ValueError, match="no training rows"):
        fit_linear_stack(
            torch.zeros(1, 10, 3), torch.zeros(10, dtype=torch.long), torch.zeros(1, 10).bool(), 2
        )


def test_layer_chunks_do_not_change_results():
    """Chunking is a memory/cache layout choice only: every problem keeps its own state."""
    X = torch.from_numpy(np.stack([planted(n=200, seed=s)[0] for s in range(4)])).float()
    y = torch.from_numpy(planted(n=200)[1])
    train = torch.from_numpy(np.random.default_rng(1).random((2, 200)) < 0.7)
    one, four = (fit_linear_stack(X, y, train, 4, layers_per_chunk=c) for c in (1, 4))
    torch.testing.assert_close(one.coef, four.coef, rtol=0, atol=0)
    kw = dict(seeds=[1, 2], layer_ids=[0, 1, 2, 3])
    settings = MLPSettings(hidden=16, max_epochs=4)
    one, four = (fit_mlp_stack(X, y, train, 4, settings, layers_per_chunk=c, **kw)
                 for c in (1, 4))
    torch.testing.assert_close(one.w1, four.w1, rtol=0, atol=0)
