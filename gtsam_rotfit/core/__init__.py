"""The numpy-only shared core: linear algebra, rotations, validation, result types, exceptions."""
