"""Reward predictors, the ensemble that fits them to preferences, and its normalisation."""
