"""The simulation provider of this package: every phantom here by name, for ``algorithms.simulate``."""

from __future__ import annotations

from collections.abc import Callable

from algorithms.phantoms.labelled import LabelledPhantom
from algorithms.phantoms.materials import (
    MATERIAL_PHANTOMS,
    TOPOLOGY_PHANTOMS,
    five_disks,
    foam,
)
from algorithms.phantoms.shepp_logan import shepp_logan_3d_phantom, shepp_logan_phantom
from algorithms.simulate import SimulatedData, SimulationRequest, simulate_labelled_phantom


def _make(request: SimulationRequest, name: str) -> LabelledPhantom:
    opts = dict(request.options)
    if name == "foam":  # the random phantom follows the request's seed
        return foam(
            seed=int(opts.get("phantom_seed", request.seed)), holes=int(opts.get("holes", 150))
        )
    if name == "five_disks":
        return five_disks(distinct=bool(opts.get("distinct", False)))
    makers: dict[str, Callable[[], LabelledPhantom]] = {
        "shepp_logan": shepp_logan_phantom,
        "shepp_logan_3d": shepp_logan_3d_phantom,
        **MATERIAL_PHANTOMS,
        **TOPOLOGY_PHANTOMS,
    }
    return makers[name]()


def _provider(name: str) -> Callable[[SimulationRequest], SimulatedData]:
    def provide(request: SimulationRequest) -> SimulatedData:
        return simulate_labelled_phantom(_make(request, name), request)

    provide.__doc__ = f"Noise-free analytic data and truth of the {name!r} phantom."
    return provide


_NAMES = ("shepp_logan", "shepp_logan_3d", *MATERIAL_PHANTOMS, *TOPOLOGY_PHANTOMS)

PHANTOMS: dict[str, Callable[[SimulationRequest], SimulatedData]] = {
    name: _provider(name) for name in _NAMES
}
