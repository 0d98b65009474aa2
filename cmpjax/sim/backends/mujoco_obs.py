"""The ``mujoco`` backend's observation copy-out: a few memory copies per world, then batch-wide
gathers (numpy + C MuJoCo only, imported by the worker processes).

After ``mj_forward`` every value an observation reads lies in ``MjData``'s fixed buffer: the frames
(``xpos, xquat, site_xpos, site_xmat``), velocities (``cvel``), centres of mass (``subtree_com``),
the motion subspace (``cdof``), the sparse inertia (``M``), the six generalized forces ``FRC``
and ``sensordata``, where one ``mjSENS_CONTACT`` sensor per tracked contact
pair (``add_pair_sensors``) sums the pair's contacts in C. ``ObsPlan`` merges those fields into a
few contiguous runs of that buffer; per world, ``copy_world`` writes the runs into one row of a
``(B, S)`` span buffer (one numpy copy per run where a per-field copy-out makes ~20 Python calls
and gathers; timings in ``benchmarks/README.md``), and ``fill_raw`` turns the rows into the raw
observation buffers (``mujoco_worlds.raw_shapes``) for a whole slice of the batch at once:

  tcp_pos, tcp_mat, xpos, xquat, cvel, com_root, frc: columns of the span;
  M (nv, nv):  the scatter ``mj_fullM`` does (``mju_sym2dense``), its indices found once by
               scattering 1 .. nM through ``mj_fullM``;
  jac (A, 6, nv): MuJoCo's ``mj_jac`` at each TCP site p: for every dof j of the site body's chain,
               ``[cdof_lin_j + cdof_ang_j x (p - subtree_com[root]); cdof_ang_j]``, 0 elsewhere;
  contact_force (npair,): the normal forces (``mj_contactForce``'s first component, the same
               efc rows as ``normal_force_rows``) summed over the sensor's ``PAIR_SLOTS`` slots. A
               world with more matching contacts than slots is caught per world and gets the exact
               sum from ``pair_forces`` in its row instead.

The values are the ones ``mj_jacSite``, ``mj_fullM`` and ``pair_forces`` give (tests compare them);
the contact sums may differ in the last bit (another summation order).
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

FRC = ("qfrc_bias", "qfrc_gravcomp", "qfrc_smooth", "qfrc_constraint", "qfrc_passive", "qfrc_actuator")
PAIR_SLOTS = 16          # contacts one pair sensor reports (more are caught and summed exactly)
MAX_GAP = 1024           # bytes between two fields below which one run copies both (and the gap)
SENSOR_PREFIX = "cmpjax_pair"
_SLOT = 4                # values per sensor slot: found, force (3)
_FOUND_FORCE = (1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)) | (1 << int(mujoco.mjtConDataField.mjCONDATA_FORCE))


def geoms_of(model: mujoco.MjModel, name: str) -> tuple[mujoco.mjtObj, list[int]]:
    """A contact-pair entry (``SensorSpec.contact_pairs``): a geom name, else a body name meaning
    all geoms of that body. Returns the object type and the geom ids."""
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if g >= 0:
        return mujoco.mjtObj.mjOBJ_GEOM, [g]
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if b < 0:
        raise ValueError(f"contact pair entry {name!r} is neither a geom nor a body")
    return mujoco.mjtObj.mjOBJ_BODY, [int(i) for i in np.nonzero(model.geom_bodyid == b)[0]]


def add_pair_sensors(spec: mujoco.MjSpec, model: mujoco.MjModel, pairs) -> None:
    """Append to ``spec`` one contact sensor per pair ``(a, b)`` (``model`` = ``spec`` compiled,
    to resolve the names): data ``found force`` in ``PAIR_SLOTS`` slots, no reduction. Sensors
    do not change the physics (tests check bit-for-bit). Raises ValueError on a pair whose two
    sides share a geom (the sensor would match contacts the pair does not mean)."""
    for k, (a, b) in enumerate(pairs):
        (ta, ga), (tb, gb) = geoms_of(model, a), geoms_of(model, b)
        if set(ga) & set(gb):
            raise ValueError(f"contact pair {(a, b)!r}: both sides hold geom(s) {sorted(set(ga) & set(gb))}")
        spec.add_sensor(name=f"{SENSOR_PREFIX}{k}", type=mujoco.mjtSensor.mjSENS_CONTACT, objtype=ta, objname=a,
                        reftype=tb, refname=b, intprm=[_FOUND_FORCE, 0, PAIR_SLOTS])


def _address(d: mujoco.MjData, field: str) -> int:
    return np.asarray(getattr(d, field)).ctypes.data


@dataclasses.dataclass(frozen=True, eq=False)
class ObsPlan:
    """Where the observation lies in one world's span row (static, picklable).

    Attributes:
      runs: ``((first field, float64 count), ...)`` copied per world, in span order.
      offsets: (len(runs),) byte offset of each run's first field from ``d.qpos`` (checked per MjData).
      width: S, float64 columns of a span row.
      direct: span columns of frc, tcp_pos, tcp_mat, xpos, xquat, cvel, com_root, in raw order.
      m_cols, m_zero: (nv * nv,) span column of each dense M entry, and where M is structurally 0.
      cdof: (nv, 6) span columns.  chain: (A, nv) dofs moving each TCP site.
      site_pos, site_com: (A, 3) span columns of each TCP site and its root body's subtree COM.
      found: (npair,) span column of each pair sensor's count of matching contacts.
      normal: (npair, PAIR_SLOTS) span columns of its slots' normal forces.
    """

    runs: tuple
    offsets: tuple
    width: int
    direct: np.ndarray
    m_cols: np.ndarray
    m_zero: np.ndarray
    cdof: np.ndarray
    chain: np.ndarray
    site_pos: np.ndarray
    site_com: np.ndarray
    found: tuple
    normal: np.ndarray

    def sources(self, d: mujoco.MjData) -> list:
        """float64 views of ``d``'s memory, one per run (they keep ``d`` alive). Raises if ``d``
        is laid out unlike the plan's model."""
        base = _address(d, "qpos")
        out = []
        for (field, n), off in zip(self.runs, self.offsets):
            a = getattr(d, field)
            if a.dtype != np.float64 or _address(d, field) - base != off:
                raise ValueError(f"MjData field {field!r} is not where the observation plan expects it")
            out.append(np.lib.stride_tricks.as_strided(a.reshape(-1), shape=(n,), strides=(8,), writeable=False))
        return out


def obs_plan(model: mujoco.MjModel, tcp_sites, body_ids, body_root, npair: int) -> ObsPlan:
    """The plan for ``model`` (which carries the pair sensors of ``add_pair_sensors`` when
    ``npair``), its TCP sites and tracked bodies."""
    d = mujoco.MjData(model)
    nv = model.nv
    fields = ["xpos", "xquat", "site_xpos", "site_xmat", "subtree_com", "cdof", "M", "cvel", *FRC]
    sensors = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{SENSOR_PREFIX}{k}") for k in range(npair)]
    if any(s < 0 for s in sensors):
        raise ValueError(f"the model lacks the {npair} contact-pair sensors of add_pair_sensors")
    if npair:
        fields.append("sensordata")
    ext = {f: (_address(d, f), getattr(d, f).size * 8) for f in fields if getattr(d, f).size}
    runs, first_col, col = [], {}, 0       # runs: [first field, start address, end address]
    for f, (a, n) in sorted(ext.items(), key=lambda kv: kv[1][0]):
        if runs and a - runs[-1][2] < MAX_GAP:
            runs[-1][2] = max(runs[-1][2], a + n)
        else:
            col += (runs[-1][2] - runs[-1][1]) // 8 if runs else 0
            runs.append([f, a, a + n])
        first_col[f] = col + (a - runs[-1][1]) // 8
    span_width = col + ((runs[-1][2] - runs[-1][1]) // 8 if runs else 0)
    base = _address(d, "qpos")

    def cols(field: str, rows=None, width: int = 1) -> np.ndarray:
        """(len(rows), width) span columns of ``field``'s rows (all rows when None)."""
        if field not in first_col:                 # an empty field
            return np.zeros((0, width), np.int64)
        rows = np.arange(getattr(d, field).size // width) if rows is None else np.asarray(rows, np.int64)
        return first_col[field] + rows[:, None] * width + np.arange(width)

    sites = np.asarray(tcp_sites, np.int64)
    direct = np.concatenate([cols(f, None, nv).reshape(-1) for f in FRC] + [
        cols("site_xpos", sites, 3).reshape(-1), cols("site_xmat", sites, 9).reshape(-1),
        cols("xpos", body_ids, 3).reshape(-1), cols("xquat", body_ids, 4).reshape(-1),
        cols("cvel", body_ids, 6).reshape(-1), cols("subtree_com", body_root, 3).reshape(-1)])
    # mj_fullM scatters the sparse M: push 1 .. nM through it to learn where each entry goes
    d.M[:] = np.arange(1, d.M.size + 1)
    dense = np.zeros((nv, nv))
    mujoco.mj_fullM(model, d, dense)
    src = np.rint(dense).astype(np.int64).reshape(-1) - 1
    m_cols = cols("M").reshape(-1)[np.maximum(src, 0)] if d.M.size else np.zeros(nv * nv, np.int64)
    chain = np.zeros((len(sites), nv), bool)
    for a, s in enumerate(sites):
        body = model.body_weldid[model.site_bodyid[s]]
        j = model.body_dofadr[body] + model.body_dofnum[body] - 1 if model.body_dofnum[body] else -1
        while j >= 0:
            chain[a, j] = True
            j = model.dof_parentid[j]
    roots = model.body_rootid[model.site_bodyid[sites]]
    if npair:
        adr = np.asarray(model.sensor_adr[sensors], np.int64)
        sens = cols("sensordata").reshape(-1)
        found = tuple(int(sens[a]) for a in adr)
        normal = sens[adr[:, None] + _SLOT * np.arange(PAIR_SLOTS)[None, :] + 1]   # force[0] after found
    else:
        found, normal = (), np.zeros((0, PAIR_SLOTS), np.int64)
    return ObsPlan(runs=tuple((f, (e - a) // 8) for f, a, e in runs),
                   offsets=tuple(a - base for _, a, _ in runs), width=span_width, direct=direct,
                   m_cols=m_cols, m_zero=src < 0, cdof=cols("cdof", None, 6), chain=chain,
                   site_pos=cols("site_xpos", sites, 3), site_com=cols("subtree_com", roots, 3),
                   found=found, normal=normal)


def copy_world(m: mujoco.MjModel, d: mujoco.MjData, row: np.ndarray, sources: list, plan: ObsPlan,
               pair_weight: np.ndarray, elliptic: bool) -> None:
    """Copy world ``d``'s observation (after ``mj_forward``) into its span row ``(S,)``. A pair
    with more contacts than sensor slots gets the exact sum of ``pair_forces`` in its first slot."""
    c = 0
    for src in sources:
        n = src.shape[0]
        row[c:c + n] = src
        c += n
    exact = None
    for k, col in enumerate(plan.found):
        if row[col] > PAIR_SLOTS:
            exact = pair_forces(m, d, pair_weight, elliptic) if exact is None else exact
            row[plan.normal[k]] = 0.0
            row[plan.normal[k, 0]] = exact[k]


def fill_raw(span: np.ndarray, raw: dict, plan: ObsPlan, rows) -> None:
    """Raw observation buffers (``raw``: ``mujoco_worlds.raw_views`` of the batch) of the worlds
    ``rows`` (a slice or index array) from their span rows, all but time, qpos and qvel."""
    s = span[rows]
    B, A, nv = s.shape[0], plan.chain.shape[0], plan.chain.shape[1]
    d0 = 0
    for name in ("frc", "tcp_pos", "tcp_mat", "xpos", "xquat", "cvel", "com_root"):
        buf = raw[name]
        n = int(np.prod(buf.shape[1:], dtype=int))
        buf[rows] = s[:, plan.direct[d0:d0 + n]].reshape((B,) + buf.shape[1:])
        d0 += n
    M = s[:, plan.m_cols]
    M[:, plan.m_zero] = 0.0
    raw["M"][rows] = M.reshape(B, nv, nv)
    cdof = s[:, plan.cdof]                                    # (B, nv, 6) [ang, lin]
    jac = np.zeros((B, A, 6, nv))
    for a in range(A):
        off = s[:, plan.site_pos[a]] - s[:, plan.site_com[a]]   # (B, 3)
        ang = cdof[:, :, :3]
        lin = cdof[:, :, 3:] + np.cross(ang, off[:, None, :])
        keep = plan.chain[a][None, :, None]
        jac[:, a, :3] = np.where(keep, lin, 0.0).transpose(0, 2, 1)
        jac[:, a, 3:] = np.where(keep, ang, 0.0).transpose(0, 2, 1)
    raw["jac"][rows] = jac
    if len(plan.found):
        raw["contact_force"][rows] = s[:, plan.normal].sum(-1)


def normal_force_rows(cone_elliptic: bool, dim) -> np.ndarray:
    """Number of efc rows whose forces sum to the contact normal force: 1 (elliptic, condim 1)
    or ``2 (dim - 1)`` (pyramidal, whose edge forces each carry a unit normal component).
    Shared with the ``mjx`` backend."""
    dim = np.asarray(dim)
    return np.where(cone_elliptic | (dim == 1), 1, 2 * (dim - 1))


def pair_forces(m: mujoco.MjModel, d: mujoco.MjData, pair_weight: np.ndarray, elliptic: bool):
    """(npair,) summed contact normal force [N] per tracked geom pair from ``d.contact`` and
    ``d.efc_force`` (``pair_weight``: ``SceneIndex.pair_weight``); the per-contact reference the
    pair sensors are checked against, and the overflow path of ``copy_world``."""
    npair = pair_weight.shape[1]
    c = d.contact
    keep = (c.efc_address >= 0) & (c.exclude == 0)
    if d.ncon == 0 or not keep.any():
        return np.zeros(npair)
    adr, dim, geom = c.efc_address[keep], c.dim[keep], c.geom[keep]
    rows = normal_force_rows(elliptic, dim)
    fn = d.efc_force[adr] if np.all(rows == 1) else np.array([d.efc_force[a:a + r].sum() for a, r in zip(adr, rows)])
    return fn @ pair_weight[geom[:, 0] * m.ngeom + geom[:, 1]]
