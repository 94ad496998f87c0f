"""Installs pcdet_ev: pure Python + numba, nothing is compiled at install time."""

import re
from pathlib import Path

from setuptools import find_packages, setup

HERE = Path(__file__).resolve().parent


def read_version() -> str:
    text = (HERE / "pcdet_ev" / "version.py").read_text()
    return re.search(r'__version__ = "([^"]+)"', text).group(1)


setup(
    name="pcdet_ev",
    version=read_version(),
    description=(
        "Ev-3DOD (CVPR 2025): event-based 3D object detection in the blind time between "
        "LiDAR/camera frames, OpenPCDet-style, CPU-first (torch + numba, no spconv, no CUDA build)"
    ),
    long_description=(HERE / "README.md").read_text() if (HERE / "README.md").exists() else "",
    long_description_content_type="text/markdown",
    license="Apache-2.0",
    python_requires=">=3.9",
    packages=find_packages(include=["pcdet_ev", "pcdet_ev.*"]),
    # torch is pinned by the README/Makefile/.ci install step (torch==2.13.0 first); an open
    # range here would let pip pull a multi-GB CUDA build on a machine without torch.
    install_requires=[
        "torch>=2.0",
        "numpy>=1.23",
        "numba>=0.58",
        "easydict>=1.10",
        "pyyaml>=6.0",
        "tqdm>=4.60",
        "scipy>=1.10",
        "pillow>=9.0",  # image_0 PNGs of the datasets
    ],
    extras_require={
        "dsec": ["h5py>=3.8", "hdf5plugin>=4.0"],
        "viz": ["matplotlib>=3.6"],
        "test": ["pytest>=7.0", "pytest-xdist>=3.0", "shapely>=2.0", "hypothesis>=6.0"],
    },
    include_package_data=True,
    zip_safe=False,
)
