"""The numpy-only shared core; it imports nothing else of the package.

==========================  ==================================================
:mod:`.linalg`              stacks of 3x3 matrices in structure-of-arrays layout
:mod:`.rotation`            quaternions, matrices, Exp/Log, skew, projection
                            onto SO(3)
:mod:`.alignment`           the least-squares alignment of two point sets
                            (Umeyama: batched, weighted, with/without scale,
                            rank check)
:mod:`.validation`          input checks ("Expected ..., got ..."), PairData
:mod:`.results`             RotationEstimate, PoseEstimate, KCRBound
:mod:`.exceptions`          RotfitError, DegenerateGeometryError,
                            ConvergenceWarning
==========================  ==================================================
"""
