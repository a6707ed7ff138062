"""Adapters to the outside world: SQLAlchemy records + repositories and the object store."""
