"""Pictures of pallets (host only, matplotlib)."""

from __future__ import annotations

import io

import numpy as np

from palletjax.io import atomic_write_bytes
from palletjax.types import EnvConfig, EnvState


def _box_faces(corner: np.ndarray, dims: np.ndarray) -> list[np.ndarray]:
    """The 6 faces (4 x 3 vertices each) of an axis-aligned box."""
    x0, y0, z0 = corner
    x1, y1, z1 = corner + dims
    v = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=float
    )  # fmt: skip
    faces = [(0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (0, 3, 7, 4)]
    return [v[list(f)] for f in faces]


def render_pallet(state: EnvState, config: EnvConfig, path: str, title: str = "") -> None:
    """Draw one (unbatched) state's placed boxes in 3D, coloured by box size, to a PNG at `path`.

    The file is written atomically (temporary file, then rename).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    count = int(state.num_placed)
    corners = np.asarray(state.placed_corner)[:count]
    dims = np.asarray(state.placed_dims)[:count]
    sizes = np.asarray(state.placed_sizes)[:count]
    colours = matplotlib.colormaps["tab10"](np.arange(config.num_sizes) % 10)

    figure = plt.figure(figsize=(7, 6))
    axes = figure.add_subplot(projection="3d")
    for corner, dim, size in zip(corners, dims, sizes):
        faces = Poly3DCollection(_box_faces(corner, dim), facecolor=colours[size], edgecolor="k", linewidth=0.4)
        axes.add_collection3d(faces)
    axes.set_xlim(0, config.pallet_length)
    axes.set_ylim(0, config.pallet_width)
    axes.set_zlim(0, config.height_limit)
    axes.set_box_aspect((config.pallet_length, config.pallet_width, config.height_limit))
    axes.set_xlabel("x (in)")
    axes.set_ylabel("y (in)")
    axes.set_zlabel("z (in)")
    utilisation = float(state.placed_volume) / config.max_volume
    axes.set_title(title or f"{count} boxes, utilisation {100 * utilisation:.1f} %")
    legend = [
        Patch(facecolor=colours[i], edgecolor="k", label="x".join(map(str, size)))
        for i, size in enumerate(config.box_sizes)
    ]
    axes.legend(handles=legend, loc="upper left", fontsize=8)
    image = io.BytesIO()
    figure.savefig(image, format="png", dpi=120, bbox_inches="tight")
    plt.close(figure)
    atomic_write_bytes(path, image.getvalue())
