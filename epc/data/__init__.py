"""Data: the built-in synthetic driving world (epc.data.synthetic), file formats
(epc.data.io) and loaders of the real datasets."""
