"""Segments, the buffer they wait in, query selection and the label schedule."""
