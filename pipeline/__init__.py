"""Orchestration of elastomap: the command line, configuration, reading studies, artifacts."""
