# robot=paper: the name of the biped before rnnctl knew other robots (same as robot=biped).
defaults:
  - biped
  - _self_
name: paper
