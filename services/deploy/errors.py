"""Errors of deployment: manifests, certificates, rendered Zenoh configs, supervision."""

from __future__ import annotations

from services.errors import ServicesError


class DeployError(ServicesError):
    """A manifest, certificate directory or deployment setting is wrong; the message says what is valid."""
