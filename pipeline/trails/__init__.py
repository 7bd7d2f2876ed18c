"""Fixed-camera (ballistic) plates: chopped star trails, every image at its own epoch (issue 12).

The camera stands fixed to the ground, so its orientation model is that of
any plate; only each image's observed direction is computed at its own epoch
``t_s`` (plate-io.md, "Per-image epochs"). Modules:

``epochs``   star lists with ``t_s`` (and ``trail``): identification on the
             trails at one reference epoch, each image's star and epoch, the
             per-trail summary of the residuals.
``passfit``  a satellite pass: a polynomial in time fitted to its directions,
             degree by significance, interpolated at requested epochs.
"""
