"""Many problems on any executor: :func:`fit_many` over point-pair files or
arrays, in work units that any ``concurrent.futures.Executor`` runs (a local
process pool, a Dask cluster's ``Client(address).get_executor()``), with
one results table (:func:`write_table`, CSV or JSON).

=====================  ===================================================
:mod:`.fit_many`       :func:`fit_many`, :func:`write_table`, the work units
=====================  ===================================================
"""

from .fit_many import TABLE_COLUMNS, fit_many, write_table

__all__ = ["fit_many", "write_table", "TABLE_COLUMNS"]
