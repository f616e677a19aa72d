"""The Hydra configs, package data (Hydra reads them as pkg://inspection.conf when an entry point is imported)."""
