# Eq. 23 without its bracketed correction: normalized LMS, rate 2 / den.
defaults:
  - conic
  - _self_
law: nlms
