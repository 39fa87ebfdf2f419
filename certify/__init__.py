"""Certificates, statistics helpers, uncertainty, empirical checks, reports and the CLI."""
