"""Layer-wise magnet-arrangement optimisation: a multi-island genetic algorithm (DEAP).

DEAP supplies the selection (tournament), the ring migration between islands and the hall of
fame; the genome and its operators are ours because the paper's constraint (two equal groups
of opposite moment per layer) must hold through every crossover and mutation. A genome is one
block per layer: its orientation (0..5) and a group-A mask with half of the layer's magnets.
Crossover swaps whole layers, mutation either re-draws a layer's orientation or moves one magnet
from group A to group B and another back; both keep the groups equal. A population is scored in
one matrix product (`FieldTable`).

`optimise_layerwise` is the paper's Algorithm "Layer-wise Magnet Arrangement Optimization": add
a layer and optimise again until the required mean field is reached (or the layer budget ends).
Seeded: the run is reproducible (DEAP draws from Python's ``random``, which is seeded here).
"""

from __future__ import annotations

import copy
import random
import time
from dataclasses import dataclass, field

import numpy as np
from deap import base, creator, tools

from flightstack.magnets.arrays import (
    N_ORIENTATIONS,
    Arrangement,
    FieldTable,
    InterfaceGeometry,
    observation_points,
)

if not hasattr(creator, "MagnetFitness"):
    creator.create("MagnetFitness", base.Fitness, weights=(1.0,))
    creator.create("MagnetGenome", list, fitness=creator.MagnetFitness)


@dataclass(frozen=True)
class GASettings:
    """Island model: ``islands`` populations of ``population`` genomes, ring migration."""

    islands: int = 4
    population: int = 48
    generations: int = 150
    crossover_p: float = 0.7
    mutation_p: float = 0.4  # per genome
    layer_mutation_p: float = 0.3  # per layer of a mutated genome
    tournament: int = 3
    migration_every: int = 10
    migrants: int = 2
    seed: int = 0


@dataclass
class GAResult:
    arrangement: Arrangement
    objective_t: float
    history_t: list[float] = field(default_factory=list)  # best objective per generation
    evaluations: int = 0
    wall_s: float = 0.0


def _decode(genomes: list[list[int]], geom: InterfaceGeometry) -> np.ndarray:
    """Genomes -> orientation index per magnet (P, N)."""
    m = geom.magnets_per_layer
    g = np.asarray(genomes, dtype=int).reshape(len(genomes), geom.layers, m + 1)
    o = g[:, :, :1]
    return np.where(g[:, :, 1:] == 1, o, o ^ 1).reshape(len(genomes), -1)


def _random_genome(geom: InterfaceGeometry, rng: random.Random) -> list[int]:
    m = geom.magnets_per_layer
    genes: list[int] = []
    for _ in range(geom.layers):
        mask = [1] * (m // 2) + [0] * (m // 2)
        rng.shuffle(mask)
        genes += [rng.randrange(N_ORIENTATIONS), *mask]
    return genes


def genome_of(arr: Arrangement) -> list[int]:
    """The genome of a layer-wise arrangement (each layer: one orientation and its opposite)."""
    geom = arr.geometry
    o = np.asarray(arr.orientation).reshape(geom.layers, geom.magnets_per_layer)
    genes: list[int] = []
    for row in o:
        first = int(row[0])
        if not set(row.tolist()) <= {first, first ^ 1} or \
                int((row == first).sum()) != geom.magnets_per_layer // 2:
            raise ValueError(f"{arr.name}: not a layer-wise arrangement "
                             "(two equal opposite groups)")
        genes += [first, *(row == first).astype(int).tolist()]
    return genes


def _mate(a: list[int], b: list[int], block: int, rng: random.Random) -> None:
    for start in range(0, len(a), block):
        if rng.random() < 0.5:
            a[start:start + block], b[start:start + block] = b[start:start + block], \
                a[start:start + block]


def _mutate(g: list[int], block: int, p_layer: float, rng: random.Random) -> None:
    for start in range(0, len(g), block):
        if rng.random() >= p_layer:
            continue
        if rng.random() < 0.5:
            g[start] = rng.randrange(N_ORIENTATIONS)
        else:  # move one magnet from group A to B and one from B to A
            mask = range(start + 1, start + block)
            ones = [i for i in mask if g[i] == 1]
            zeros = [i for i in mask if g[i] == 0]
            i, j = rng.choice(ones), rng.choice(zeros)
            g[i], g[j] = 0, 1


def optimise(geom: InterfaceGeometry, settings: GASettings | None = None,
             start: list[Arrangement] | None = None, points_m: np.ndarray | None = None
             ) -> GAResult:
    """Maximise ``objective_field`` over layer-wise arrangements of ``geom``.

    ``start``: arrangements every island is filled with at first (copies, then evolved); by
    default the islands start from random genomes.
    """
    s = settings or GASettings()
    t0 = time.perf_counter()
    random.seed(s.seed)
    rng = random.Random(s.seed)
    pts = observation_points(geom) if points_m is None else points_m
    table = FieldTable(geom, pts)
    block = geom.magnets_per_layer + 1
    evaluations = 0

    def evaluate(pop: list) -> None:
        nonlocal evaluations
        todo = [g for g in pop if not g.fitness.valid]
        if todo:
            for g, v in zip(todo, table.objective(_decode(todo, geom)), strict=True):
                g.fitness.values = (float(v),)
            evaluations += len(todo)

    seeds = [genome_of(a) for a in start] if start else None
    islands = []
    for k in range(s.islands):
        pop = [creator.MagnetGenome(seeds[(k * s.population + i) % len(seeds)] if seeds
                                    else _random_genome(geom, rng)) for i in range(s.population)]
        evaluate(pop)
        islands.append(pop)
    hof = tools.HallOfFame(1)
    for pop in islands:
        hof.update(pop)
    history = [hof[0].fitness.values[0]]
    for gen in range(1, s.generations + 1):
        for k, pop in enumerate(islands):
            elite = tools.selBest(pop, 1)
            offspring = [copy.deepcopy(g) for g in
                         tools.selTournament(pop, len(pop) - 1, tournsize=s.tournament)]
            for a, b in zip(offspring[::2], offspring[1::2], strict=False):
                if rng.random() < s.crossover_p:
                    _mate(a, b, block, rng)
                    del a.fitness.values, b.fitness.values
            for g in offspring:
                if rng.random() < s.mutation_p:
                    _mutate(g, block, s.layer_mutation_p, rng)
                    del g.fitness.values
            offspring.append(copy.deepcopy(elite[0]))
            evaluate(offspring)
            islands[k] = offspring
        if s.islands > 1 and gen % s.migration_every == 0:
            tools.migRing(islands, s.migrants, tools.selBest, replacement=tools.selWorst)
        for pop in islands:
            hof.update(pop)
        history.append(hof[0].fitness.values[0])
    best = _decode([hof[0]], geom)[0]
    arr = Arrangement(geom, best, "optimized")
    return GAResult(arr, float(hof[0].fitness.values[0]), history, evaluations,
                    time.perf_counter() - t0)


@dataclass
class LayerwiseResult:
    """The outer loop: one GA run per layer count until the required field is met."""

    runs: list[GAResult]
    target_t: float | None

    @property
    def final(self) -> GAResult:
        return self.runs[-1]

    @property
    def met(self) -> bool:
        return self.target_t is None or self.final.objective_t >= self.target_t


def optimise_layerwise(geom: InterfaceGeometry, max_layers: int, target_t: float | None,
                       settings: GASettings | None = None) -> LayerwiseResult:
    """Algorithm "Layer-wise Magnet Arrangement Optimization": L = 1, 2, ... until the optimised
    mean field reaches ``target_t`` (``None``: optimise at ``max_layers`` only)."""
    if target_t is None:
        return LayerwiseResult([optimise(geom.with_layers(max_layers), settings)], None)
    runs = []
    for layers in range(1, max_layers + 1):
        runs.append(optimise(geom.with_layers(layers), settings))
        if runs[-1].objective_t >= target_t:
            break
    return LayerwiseResult(runs, target_t)
