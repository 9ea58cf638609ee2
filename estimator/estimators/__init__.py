"""The built-in estimators, one module each; `estimator.registry` imports each on first use."""
