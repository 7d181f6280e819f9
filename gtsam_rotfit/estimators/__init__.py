"""The numpy estimators (SVD, renormalization, FNS) and the KCR bound."""
