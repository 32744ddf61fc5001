"""Evaluation programs on top of the ``sand_jax`` library (``python -m eval.<name> --help``):

* ``eval.distances``: paper table 1 (mu+, global/local mu- and AUC) against ORB, SIFT, raw
  patches and the random-init network, on held-out pairs;
* ``eval.matching``: dense nearest-neighbour PCK, keypoint mean matching accuracy and
  homography accuracy;
* ``eval.stereo``: winner-take-all stereo on the Middlebury pair against StereoBM / StereoSGBM;
* ``eval.visualize``: feature images, distance histograms and PCK curves as PNGs.
"""
