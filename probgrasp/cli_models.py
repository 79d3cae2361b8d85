"""Command-line commands of probgrasp (registered on :data:`probgrasp.cli.app`)."""

from __future__ import annotations
