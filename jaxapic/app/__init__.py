"""The application layer over the `jaxapic` library: TOML configs and their validation (`options`,
`config`), scenes, building a runnable experiment (`build`), sweeps, run files (HDF5 output,
checkpoints, XDMF: `runfiles`), the resumable run driver (`driver`), reports (CSV, Markdown,
figures), plots and the ``jaxapic`` command (`cli`).

The library below (grid, kernels, particles, schemes, materials, dynamics, model, the time loop,
gradients, diagnostics) knows nothing of TOML, the command line or matplotlib; this layer maps its
errors to config keys.
"""
