"""The workflow layer: each stage's settings, run function and artefact (``stages``), the
pipeline of ``bsf-robust all``, the CLI generated from the settings, the report and the
plots. The only layer that writes artefacts (stage outputs with their manifests); nothing
below imports it."""
