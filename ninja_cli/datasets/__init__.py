"""Typed readers of the store's dataset kinds: cores (`coreset`), demos, models. May import the
shared top-level modules, `geometry` and `store`."""
