"""Scenes with known answers, shared by the tests and the benches (``import tests.synthetic.x``)."""
