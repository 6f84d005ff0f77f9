"""df3: decoder-free feature forecasting (DF³) inside a frozen vision foundation model."""
__version__ = "0.1.0"
