"""The image-guided-surgery display (`tiptrack serve --web`, `tiptrack view`; docs/display.md).

A browser page built on NiiVue shows the pre-operative volume as three orthogonal slices
through the tracked tip and a 3-D view, the tip with its heading, trail and 95 % uncertainty
ellipsoid, the distance to a planned target and the state of every sensor. The page server is
one more loopback OpenIGTLink client of the service (`feed`), so the estimator and Slicer's
stream never wait for a browser.
"""
