"""One module per pipeline stage: read inputs, call the library, commit exactly one version."""
