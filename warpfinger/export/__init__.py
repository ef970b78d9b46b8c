"""Viewer files of a run: USD, rerun and ParaView."""
