"""Data the project bundles and installs with the package (imported as ``warpmuscle.data`` from a
wheel; read from the source checkout's ``data/`` folder otherwise). Not code: see README.md and
each folder's licence (the data keeps its own licence; the code is Apache-2.0)."""
