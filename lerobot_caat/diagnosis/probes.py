"""Linear probes: can a target be read from some features? Ridge regression, held-out R^2."""

from __future__ import annotations

import numpy as np

# Ridge penalties tried; the one with the best R^2 on the last fifth of the training rows is used.
ALPHAS = (0.1, 1.0, 10.0, 100.0, 1000.0)


def ridge_fit_predict(
    x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, alpha: float
) -> np.ndarray:
    """Ridge regression with a bias on standardised features, fitted on the training rows."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    a, b = (x_train - mu) / sd, (x_test - mu) / sd
    a = np.hstack([a, np.ones((len(a), 1))])
    b = np.hstack([b, np.ones((len(b), 1))])
    w = np.linalg.solve(a.T @ a + alpha * np.eye(a.shape[1]), a.T @ y_train)
    return b @ w


def r2(y: np.ndarray, pred: np.ndarray) -> float:
    """Coefficient of determination."""
    return float(1 - ((y - pred) ** 2).sum() / ((y - y.mean()) ** 2).sum())


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray) -> float:
    """Held-out R^2 of a ridge probe; the penalty is chosen on the last fifth of the training rows."""
    cut = int(0.8 * len(x_train))
    val = [
        r2(y_train[cut:], ridge_fit_predict(x_train[:cut], y_train[:cut], x_train[cut:], a)) for a in ALPHAS
    ]
    best = ALPHAS[int(np.argmax(val))]
    return r2(y_test, ridge_fit_predict(x_train, y_train, x_test, best))
