"""Creep data: the bundled synthetic data set, the raw CSV format and ingest, the HDF5 store, and the Voigt-chain fit."""
