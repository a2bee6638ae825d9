"""Training pipelines (installed as ``vlar_torchrl.trainers``): demonstration collection now.

The library (``vlar_torchrl``) and the environments (``vlar_torchrl.envs``) never import
this package; only the command line does.
"""
