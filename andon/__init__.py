"""andon: networked real-time relighting for video see-through mixed reality."""

__version__ = "0.1.0"
