"""companiond: feed-forward wind and current correction for small autonomous surface vehicles."""

__version__ = "0.1.0"
