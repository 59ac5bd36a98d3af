"""Foundation of every layer: one-line input errors, file reading, settings dataclasses (the
CLI is generated from them), progress reporting and independent units on joblib or Dask."""
