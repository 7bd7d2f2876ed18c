"""The local star catalogue: built from Hipparcos-2 (or a user's file), stored as numpy, queried by cone."""
from catalogs.catalog import Catalog

__all__ = ["Catalog"]
