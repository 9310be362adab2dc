"""ERL's genetic operators (Khadka & Tumer, NeurIPS 2018: `SSNE` in their core/mod_neuro_evo.py).

Fixed-shape and exact re-statements of the reference's sequential, in-place Python loops. Each
operator is split into a *sampling* step (the random draws, as the reference makes them) and a
deterministic *apply* step, so tests can replay a hand-written list of operations and compare it
with a NumPy loop. A "unit" is an output neuron: the reference's weight row `W[i, :]` (PyTorch
weights are [out, in]) is our kernel's column `kernel[:, i]` (Flax kernels are [in, out]), so the
unit axis is the last axis of every leaf (kernels, biases, LayerNorm scales and offsets).

Crossover of two genes, for every leaf: `randint(0, 2 * units)` operations on a kernel,
`randint(0, units)` on a 1-D leaf; each picks a unit and a receiver (gene 1 or 2, even odds) and
copies the donor's unit into the receiver. Sequentially, the *first* operation that touches a unit
makes both genes equal there (to that operation's donor); later ones copy equal values.

Mutation of one gene, for every kernel (biases and LayerNorm are never mutated): with probability
min(1, 2u), u ~ U(0, 1) drawn per kernel, `randint(0, ceil(frac * size))` weights (with
replacement) are each hit by a super mutation w += N(0, (super_std w)^2) (prob super_prob), a
reset w <- N(0, 1) (prob reset_prob) or a normal mutation w += N(0, (std w)^2); then every weight
is clipped to +-1e6. Multiplicative hits commute, so only the last reset of a weight matters.

The epoch (selection and reproduction) is in `plan_epoch`; see its docstring.

Over 400 lines on purpose: each operator's sampling step stands next to the apply step that
consumes its draws, and the epoch plan next to both, so that one file can be read against the
reference's `SSNE` from top to bottom.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

Params = Any
NORMAL, SUPER, RESET = 0, 1, 2  # kinds of mutation of one weight
WEIGHT_LIMIT = 1e6  # the reference's `regularize_weight` hard limit


# --- crossover ---------------------------------------------------------------------------------
class CrossoverOps(NamedTuple):
    unit: jax.Array  # [max_ops] int32 the unit each operation copies
    to_first: jax.Array  # [max_ops] bool: gene 1 receives (else gene 2 receives)
    count: jax.Array  # [] int32 operations actually made (the first `count`)


def crossover_max_ops(shape: tuple[int, ...]) -> int:
    units = shape[-1]
    return 2 * units if len(shape) >= 2 else units


def _below(u: jax.Array, n: int | jax.Array) -> jax.Array:
    """randint(0, n) from uniforms u in [0, 1) (one random call serves many draws)."""
    return jnp.minimum(jnp.floor(u * n), jnp.maximum(n - 1, 0)).astype(jnp.int32)


def crossover_num_uniforms(shape: tuple[int, ...]) -> int:
    return 1 + 2 * crossover_max_ops(shape)


def crossover_ops(u: jax.Array, shape: tuple[int, ...]) -> CrossoverOps:
    """The reference's draws for one leaf, from `crossover_num_uniforms(shape)` uniforms:
    count ~ randint(0, max_ops), then each operation's unit and receiver."""
    max_ops = crossover_max_ops(shape)
    return CrossoverOps(
        unit=_below(u[1 : 1 + max_ops], shape[-1]),
        to_first=u[1 + max_ops :] < 0.5,
        count=_below(u[0], max_ops),
    )


def gene_num_uniforms(gene: Params, per_leaf) -> int:
    return sum(per_leaf(x.shape) for x in jax.tree.leaves(gene))


def _split_uniforms(u: jax.Array, gene: Params, per_leaf) -> list[jax.Array]:
    sizes = [per_leaf(x.shape) for x in jax.tree.leaves(gene)]
    starts = [sum(sizes[:i]) for i in range(len(sizes))]
    return [u[a : a + n] for a, n in zip(starts, sizes, strict=True)]


def crossover_leaf(w1: jax.Array, w2: jax.Array, ops: CrossoverOps) -> tuple[jax.Array, jax.Array]:
    """Both children of one leaf after the operations `ops`, applied in order."""
    max_ops = ops.unit.shape[0]
    index = jnp.arange(max_ops)
    first = (
        jnp.full((w1.shape[-1],), max_ops)
        .at[ops.unit]
        .min(jnp.where(index < ops.count, index, max_ops))
    )  # [units] the first operation that touches each unit (max_ops: none)
    touched = first < max_ops
    donor_is_second = ops.to_first[jnp.minimum(first, max_ops - 1)]
    shared = jnp.where(donor_is_second, w2, w1)
    return jnp.where(touched, shared, w1), jnp.where(touched, shared, w2)


def crossover(
    key: jax.Array, gene1: Params, gene2: Params, uniforms: jax.Array | None = None
) -> tuple[Params, Params]:
    """ERL's `crossover_inplace(gene1, gene2)` on a pair of parameter pytrees.

    `uniforms` ([gene_num_uniforms(gene1, crossover_num_uniforms)], drawn from `key` if None)
    are all the random draws of the crossover.
    """
    leaves1, treedef = jax.tree.flatten(gene1)
    leaves2 = treedef.flatten_up_to(gene2)
    if uniforms is None:
        uniforms = jax.random.uniform(key, (gene_num_uniforms(gene1, crossover_num_uniforms),))
    per_leaf = _split_uniforms(uniforms, gene1, crossover_num_uniforms)
    children = [
        crossover_leaf(a, b, crossover_ops(u, a.shape))
        for u, a, b in zip(per_leaf, leaves1, leaves2, strict=True)
    ]
    return (
        jax.tree.unflatten(treedef, [c[0] for c in children]),
        jax.tree.unflatten(treedef, [c[1] for c in children]),
    )


# --- mutation ----------------------------------------------------------------------------------
class MutationOps(NamedTuple):
    index: jax.Array  # [max_ops] int32 flat index of the weight each operation hits
    kind: jax.Array  # [max_ops] int32 NORMAL | SUPER | RESET
    noise: jax.Array  # [max_ops] N(0, 1) draw of each operation
    count: jax.Array  # [] int32 operations actually made (the first `count`)


def mutation_max_ops(size: int, frac: float) -> int:
    return max(1, math.ceil(frac * size))


def mutation_ops(
    u: jax.Array, z: jax.Array, size: int, frac: float, super_prob: float, reset_prob: float
) -> MutationOps:
    """The reference's draws for one kernel of `size` weights, from 3 + 2 max_ops uniforms `u`
    and max_ops normals `z` (max_ops = mutation_max_ops(size, frac))."""
    max_ops = mutation_max_ops(size, frac)
    gate = u[0] < 2.0 * u[1]  # random() < ssne_prob, ssne_prob = 2 U(0, 1)
    count = _below(u[2], max_ops) if frac > 0 else jnp.zeros((), jnp.int32)
    r = u[3 + max_ops :]
    kind = jnp.where(r < super_prob, SUPER, jnp.where(r < super_prob + reset_prob, RESET, NORMAL))
    return MutationOps(
        index=_below(u[3 : 3 + max_ops], size),
        kind=kind.astype(jnp.int32),
        noise=z,
        count=jnp.where(gate, count, 0).astype(jnp.int32),
    )


def mutate_leaf(w: jax.Array, ops: MutationOps, std: float, super_std: float) -> jax.Array:
    """One kernel after the operations `ops`, exactly as if applied one after another."""
    flat = w.reshape(-1)
    max_ops = ops.index.shape[0]
    k = jnp.arange(max_ops)
    valid = k < ops.count
    is_reset = valid & (ops.kind == RESET)
    last_reset = jnp.full(flat.shape, -1).at[ops.index].max(jnp.where(is_reset, k, -1))
    base = jnp.where(last_reset >= 0, ops.noise[jnp.maximum(last_reset, 0)], flat)
    strength = jnp.where(ops.kind == SUPER, super_std, std)
    after_reset = valid & ~is_reset & (k > last_reset[ops.index])
    factor = (
        jnp.ones_like(flat)
        .at[ops.index]
        .multiply(jnp.where(after_reset, 1.0 + strength * ops.noise, 1.0))
    )  # w += N(0, (s w)^2)  <=>  w *= 1 + s z
    return jnp.clip(base * factor, -WEIGHT_LIMIT, WEIGHT_LIMIT).reshape(w.shape)


def mutation_num_draws(gene: Params, frac: float) -> tuple[int, int]:
    """(uniforms, normals) one mutation of `gene` draws."""
    sizes = [mutation_max_ops(w.size, frac) for w in jax.tree.leaves(gene) if w.ndim == 2]
    return sum(3 + 2 * m for m in sizes), sum(sizes)


def mutate(
    key: jax.Array,
    gene: Params,
    frac: float,
    std: float,
    super_prob: float,
    super_std: float,
    reset_prob: float,
    draws: tuple[jax.Array, jax.Array] | None = None,
) -> Params:
    """ERL's `mutate_inplace(gene)`: only kernels (2-D leaves) mutate.

    `draws` = (uniforms, normals) shaped as `mutation_num_draws(gene, frac)` (drawn from `key`
    if None) are all the random draws of the mutation.
    """
    if draws is None:
        num_u, num_z = mutation_num_draws(gene, frac)
        key_u, key_z = jax.random.split(key)
        draws = jax.random.uniform(key_u, (num_u,)), jax.random.normal(key_z, (num_z,))
    u, z = draws
    leaves, treedef = jax.tree.flatten(gene)
    out, at_u, at_z = [], 0, 0
    for w in leaves:
        if w.ndim == 2:
            m = mutation_max_ops(w.size, frac)
            ops = mutation_ops(
                u[at_u : at_u + 3 + 2 * m], z[at_z : at_z + m], w.size, frac, super_prob, reset_prob
            )
            w = mutate_leaf(w, ops, std, super_std)
            at_u, at_z = at_u + 3 + 2 * m, at_z + m
        out.append(w)
    return jax.tree.unflatten(treedef, out)


# --- selection and the epoch plan --------------------------------------------------------------
def tournament(order: jax.Array, draws: jax.Array) -> jax.Array:
    """Winners of tournaments over ranks: draws [num, size] ranks in [0, N), best rank wins."""
    return order[draws.min(axis=1)]


class EpochDraws(NamedTuple):
    """The epoch's random draws (uniforms in [0, 1) unless said otherwise)."""

    tournament: jax.Array  # [N - E, size] int32 ranks drawn by each tournament
    offspring_dup: jax.Array  # [] picks the offspring duplicated when their number is odd
    shuffle: jax.Array  # [N] priorities that shuffle the unselected individuals
    unselect_dup: jax.Array  # [] picks the unselected duplicated when their number is odd
    elite_pick: jax.Array  # [N] per unselected pair: which new elite is its first parent
    offspring_pick: jax.Array  # [N] per unselected pair: which offspring is its second parent
    cross_coin: jax.Array  # [N] per selected pair: crosses if < crossover_prob


def sample_epoch_draws(key: jax.Array, pop_size: int, num_elites: int, size: int) -> EpochDraws:
    n, num_tournament = pop_size, (pop_size - num_elites) * size
    u = jax.random.uniform(key, (num_tournament + 2 + 4 * n,))  # one random call for all
    rest = u[num_tournament:]
    return EpochDraws(
        tournament=_below(u[:num_tournament], n).reshape(n - num_elites, size),
        offspring_dup=rest[0],
        shuffle=rest[2 : 2 + n],
        unselect_dup=rest[1],
        elite_pick=rest[2 + n : 2 + 2 * n],
        offspring_pick=rest[2 + 2 * n : 2 + 3 * n],
        cross_coin=rest[2 + 3 * n :],
    )


class Plan(NamedTuple):
    """What each slot of the next population is made of (indices into the old population)."""

    parent_a: jax.Array  # [N] int32 the slot is a copy of this individual, or the first parent
    parent_b: jax.Array  # [N] int32 second parent (where `cross`)
    cross: jax.Array  # [N] bool: the slot is a child of crossover(parent_a, parent_b)
    take_b: jax.Array  # [N] bool: ...the child on parent_b's side
    pair: jax.Array  # [N] int32 id of that crossover (both children share its operations)
    mutate: jax.Array  # [N] bool: may mutate (every slot except the new elites)
    is_elite: jax.Array  # [N] bool: old individual i was an elite
    is_selected: jax.Array  # [N] bool: old individual i won a tournament


def plan_epoch(
    fitness: jax.Array, draws: EpochDraws, num_elites: int, crossover_prob: float
) -> Plan:
    """ERL's `SSNE.epoch` as a plan: which old individuals make each new slot.

    The reference, on N individuals ranked by fitness with E elites:
      1. tournaments: N - E winners (the best of `size` random ranks each); the unique winners,
         in ascending index order, are the "offsprings", plus one duplicate if their number is odd;
      2. the rest (neither elite nor offspring) are "unselects", shuffled;
      3. elite j is copied into the j-th unselect slot (or the next offspring slot if none is left):
         these are the new elites, never mutated;
      4. the remaining unselects, paired (one duplicated if odd), become the two children of a
         crossover between a random new elite and a random offspring;
      5. offspring pairs cross with probability `crossover_prob`;
      6. every slot but the new elites mutates with probability `mutation_prob` (in `apply_plan`).
    Every parent is read from the old population, as in the reference (whose in-place copies only
    differ when an elite would be overwritten before being copied, with fewer unselects than
    elites). The one step not reproduced: an offspring pair that contains the duplicated
    offspring does not cross (the reference would cross that individual a second time).
    """
    n = fitness.shape[0]
    slots = jnp.arange(n)
    order = jnp.argsort(fitness, stable=True)[::-1]  # best first (the reference's reversed sort)
    elites = order[:num_elites]
    winners = tournament(order, draws.tournament)  # [N - E]
    is_off = jnp.zeros(n, bool).at[winners].set(True)
    is_elite = jnp.zeros(n, bool).at[elites].set(True)
    is_unsel = ~is_off & ~is_elite

    # Offspring list: unique winners ascending, then a duplicate if odd. [N + 1] (padded).
    num_off = is_off.sum()
    off_sorted = jnp.argsort(jnp.where(is_off, slots, n + slots))
    dup = off_sorted[_below(draws.offspring_dup, num_off)]
    odd_off = num_off % 2 == 1
    off_list = jnp.concatenate([off_sorted, jnp.zeros(1, off_sorted.dtype)])
    off_list = off_list.at[num_off].set(jnp.where(odd_off, dup, off_list[num_off]))
    off_len = num_off + odd_off

    # Unselects, shuffled. [N] (padded)
    num_unsel = is_unsel.sum()
    unsel = jnp.argsort(jnp.where(is_unsel, draws.shuffle, 2.0))

    # 3. new elites: slot of elite j = j-th unselect, else the next offspring (popped).
    j = jnp.arange(num_elites)
    elite_slots = jnp.where(
        j < num_unsel, unsel[jnp.minimum(j, n - 1)], off_list[jnp.clip(j - num_unsel, 0, n)]
    )
    popped = jnp.maximum(num_elites - num_unsel, 0)  # offsprings used as elite slots
    off_rem_len = off_len - popped

    def off_rem(i):
        return off_list[jnp.clip(i + popped, 0, n)]

    parent_a = slots
    parent_b = slots
    cross = jnp.zeros(n, bool)
    take_b = jnp.zeros(n, bool)
    pair = jnp.zeros(n, jnp.int32)
    mutate = jnp.ones(n, bool)

    # 5. selected pairs (before the unselects' writes: those slots are disjoint, except popped
    # offsprings that became elites, which the elite write below overrides).
    num_sel_pairs = off_rem_len // 2
    q = jnp.arange(n // 2 + 1)
    first, second = off_rem(2 * q), off_rem(2 * q + 1)
    has_dup = odd_off & (2 * q + 1 == off_rem_len - 1)  # the pair holding the duplicate
    crosses = (q < num_sel_pairs) & (draws.cross_coin[q] < crossover_prob) & ~has_dup
    drop = n  # out of range: dropped by the scatter
    for slot, is_b in ((first, False), (second, True)):
        target = jnp.where(crosses, slot, drop)
        parent_a = parent_a.at[target].set(first, mode="drop")
        parent_b = parent_b.at[target].set(second, mode="drop")
        cross = cross.at[target].set(True, mode="drop")
        take_b = take_b.at[target].set(is_b, mode="drop")
        pair = pair.at[target].set(n + q, mode="drop")

    # 4. unselect pairs: remaining unselects, (u0, u1), (u2, u3), ...; odd: the last with a dup.
    num_rem = jnp.maximum(num_unsel - num_elites, 0)

    def rem(i):
        return unsel[jnp.clip(i + num_elites, 0, n - 1)]

    p = jnp.arange(n // 2 + 1)
    num_pairs = (num_rem + 1) // 2
    in_pair = p < num_pairs
    mother = elites[_below(draws.elite_pick[p], num_elites)]  # a new elite's content
    father = off_rem(_below(draws.offspring_pick[p], off_rem_len))
    is_last_odd = (num_rem % 2 == 1) & (p == num_pairs - 1)
    rem_dup = rem(_below(draws.unselect_dup, num_rem))
    slot_a = rem(2 * p)
    slot_b = jnp.where(is_last_odd, rem_dup, rem(2 * p + 1))
    # Full pairs first, then the odd pair (its duplicate overrides the earlier write, as in the
    # reference's sequential loop; a self-pair (x, x) ends as a plain copy of the offspring).
    for last in (False, True):
        sel = in_pair & (is_last_odd == last)
        self_pair = slot_a == slot_b
        for slot, is_b in ((slot_a, False), (slot_b, True)):
            target = jnp.where(sel, slot, drop)
            plain = self_pair
            parent_a = parent_a.at[target].set(jnp.where(plain, father, mother), mode="drop")
            parent_b = parent_b.at[target].set(father, mode="drop")
            cross = cross.at[target].set(~plain, mode="drop")
            take_b = take_b.at[target].set(is_b & ~plain, mode="drop")
            pair = pair.at[target].set(p, mode="drop")

    # 3. (written last: a popped offspring slot that became an elite is an elite copy)
    parent_a = parent_a.at[elite_slots].set(elites)
    cross = cross.at[elite_slots].set(False)
    take_b = take_b.at[elite_slots].set(False)
    mutate = mutate.at[elite_slots].set(False)
    return Plan(
        parent_a=parent_a.astype(jnp.int32),
        parent_b=parent_b.astype(jnp.int32),
        cross=cross,
        take_b=take_b,
        pair=pair.astype(jnp.int32),
        mutate=mutate,
        is_elite=is_elite,
        is_selected=is_off,
    )


def apply_plan(
    key: jax.Array,
    pop: Params,
    plan: Plan,
    mutation_prob: float,
    mutation_kwargs: dict[str, float],
) -> Params:
    """The next population (every leaf [N, ...]) from the old one and a plan; vmapped by slot.

    All random draws are made up front, in three calls: per crossover (pair id) its uniforms,
    per slot its mutation's uniforms (plus its mutate-or-not coin) and normals.
    """
    key_cross, key_mut_u, key_mut_z = jax.random.split(key, 3)
    n = plan.parent_a.shape[0]
    one = jax.tree.map(lambda x: x[0], pop)
    num_pair_ids = n + n // 2 + 1  # unselected pairs 0..n//2, selected pairs n..n + n//2
    cross_u = jax.random.uniform(
        key_cross, (num_pair_ids, gene_num_uniforms(one, crossover_num_uniforms))
    )
    num_u, num_z = mutation_num_draws(one, mutation_kwargs["frac"])
    mut_u = jax.random.uniform(key_mut_u, (n, num_u + 1))
    mut_z = jax.random.normal(key_mut_z, (n, num_z))
    do_mutate = plan.mutate & (mut_u[:, -1] < mutation_prob)

    def one_slot(a, b, cross, take_b, pair, mutates, u, z):
        gene_a = jax.tree.map(lambda x: x[a], pop)
        gene_b = jax.tree.map(lambda x: x[b], pop)
        child_a, child_b = crossover(None, gene_a, gene_b, cross_u[pair])
        child = jax.tree.map(
            lambda g, ca, cb: jnp.where(cross, jnp.where(take_b, cb, ca), g),
            gene_a,
            child_a,
            child_b,
        )
        mutated = mutate(None, child, **mutation_kwargs, draws=(u[:-1], z))
        return jax.tree.map(lambda m, c: jnp.where(mutates, m, c), mutated, child)

    return jax.vmap(one_slot)(
        plan.parent_a, plan.parent_b, plan.cross, plan.take_b, plan.pair, do_mutate, mut_u, mut_z
    )
