"""Offline evaluation (research): scoring models on episodes, intervals, metrics.json, plots."""
