"""lftrack: Yan & Fang's input-observer leader-follower tracking as asynchronous agents over Zenoh."""

__version__ = "0.1.0"
