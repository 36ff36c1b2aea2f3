"""Temporary re-export of :mod:`schemas.atomic` for ``pipeline/video/`` and its tests, which are
being edited elsewhere; delete once they import ``schemas.atomic``."""

from schemas.atomic import temp_path, write_bytes_atomic, write_json_atomic, write_parquet_atomic

__all__ = ["temp_path", "write_bytes_atomic", "write_json_atomic", "write_parquet_atomic"]
