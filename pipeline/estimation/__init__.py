"""Tissue estimation at insertion: virtual patients, the insertion test, the estimator and the retune."""
