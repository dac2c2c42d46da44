"""Python clients for the junction intersection simulator server.

For now this package only knows how to find the ``junction`` executable; the Gymnasium,
Gymnasium-vector and PettingZoo clients arrive with later work.
"""

from junction_gym.binary import BinaryNotFoundError, find_binary

__version__ = "0.1.0"

__all__ = ["BinaryNotFoundError", "__version__", "find_binary"]
