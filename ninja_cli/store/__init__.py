"""Versioned, immutable zarr datasets with lineage (see DESIGN.md, Datasets)."""

from ninja_cli.store.commit import DatasetWriter, writer
from ninja_cli.store.refs import Ref, parse_ref
from ninja_cli.store.store import Dataset, Store

__all__ = ["Dataset", "DatasetWriter", "Ref", "Store", "parse_ref", "writer"]
