"""Only the optional C part of the receive fast path; everything else is in pyproject.toml.

``optional=True``: where no C compiler or Python headers are found the install goes on, and
the station uses the Python walk (gcs_formation/mavlink/codec.py), which gives the same results.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("gcs_formation.mavlink._fastwalk",
                             ["gcs_formation/mavlink/_fastwalk.c"],
                             extra_compile_args=["-O2"], optional=True)])
