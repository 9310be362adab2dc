"""`python -m experiments.run --help`: every key with its default and its one-line meaning.

The meanings are the comments of the fields of `cemrl_jax.Config` and `RunOptions` in their
source (the comment on a field's line, else the comment block right above it), so the help and the
code cannot drift apart; the defaults are those of the composed config (the `ant` and `cem_td3`
presets over Config's defaults).
"""

from __future__ import annotations

import dataclasses
import inspect
import io
import re
import textwrap
import tokenize

HEADER = """\
python -m experiments.run [key=value ...]: train CEM-RL (CEM-TD3 on Brax ant by default).
  python -m experiments.run env=hopper num_seeds=10     10 seeds vmapped in one program
  python -m experiments.run -m env=hopper seed=0,1,2    a sweep, one run after another
  python -m experiments.run resume=<run dir>            continue a stopped run
"""

FOOTER = """\
Each key above can be given as key=value (lists as 'actor_hidden=[64,64]'); env= and algo= pick a
preset, whose values the keys given next to it override. A run writes config.yaml, metrics.csv,
tb/, checkpoints/, policy/ and run.log into its directory (runs/<env>/<algo>/<time>-seed<k>,
-seed<k>-<k+n-1> for num_seeds=n, runs/sweeps/<time>/<job>-<env>-<algo>-seed... in a sweep, or
hydra.run.dir=<dir>). Exit status: 0 done, 2 refused before anything ran, 3 non-finite values,
4 a file or folder could not be written, 5 stopped at once by a second Ctrl-C, 128+signal stopped
after a checkpoint (130 Ctrl-C, 143 SIGTERM).
"""


def field_comments(cls) -> dict[str, str]:
    """{field: its comment} from the class's source."""
    source = textwrap.dedent(inspect.getsource(cls))
    lines = source.splitlines()
    comments: dict[int, str] = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string.lstrip("#").strip()
    names = {f.name for f in dataclasses.fields(cls)}
    out = {}
    for number, line in enumerate(lines, start=1):
        match = re.match(r"\s+(\w+)\s*:", line)
        if not match or match.group(1) not in names or match.group(1) in out:
            continue
        text = comments.get(number)
        if text is None:  # the comment block right above, less section rulers
            block, above = [], number - 1
            while above in comments and lines[above - 1].strip().startswith("#"):
                if not comments[above].startswith("---"):
                    block.insert(0, comments[above])
                above -= 1
            text = " ".join(block)
        out[match.group(1)] = text
    return out


def _fmt(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    if isinstance(value, list | tuple):
        return "[" + ",".join(str(v) for v in value) + "]"
    return str(value)


def _default(field: dataclasses.Field, values: dict) -> str:
    """The composed default of `field`; a key that an algorithm sets (null in the composed
    config) shows the default algorithm's value and every other algorithm's own, e.g.
    `[400,300]; erl: [128,128]`."""
    from cemrl_jax import algos
    from cemrl_jax.config import Config

    value = values.get(field.name, field.default)
    own = {n: algos.defaults(n)[field.name] for n in algos.names()
           if field.name in algos.defaults(n)}
    if value is not None or not own:
        return _fmt(value)
    algo = values.get("algo", Config.algo)
    value = getattr(Config(algo=algo), field.name)
    others = [f"{n}: {_fmt(v)}" for n, v in own.items() if n != algo and v != value]
    return "; ".join([_fmt(value), *others])


def help_text() -> str:
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from cemrl_jax.config import Config
    from experiments.driver import RunOptions
    from experiments.run import CONF_DIR, _register_hydra, group_options

    _register_hydra()  # the `cemrl_config` node

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        values = OmegaConf.to_container(compose(config_name="config"), resolve=False)
    sections = [
        ("Config keys (cemrl_jax.Config: what is computed)", Config),
        ("Runner keys (how a run is driven)", RunOptions),
    ]
    width = max(len(f.name) for cls in (Config, RunOptions) for f in dataclasses.fields(cls))
    out = [HEADER, "== Groups =="]
    for group in ("env", "algo"):
        out.append(f"  {group}=<name>   one of: {', '.join(group_options(group))}")
    for title, cls in sections:
        out += ["", f"== {title}: key (default) meaning =="]
        comments = field_comments(cls)
        for field in dataclasses.fields(cls):
            default = _default(field, values)
            meaning = comments.get(field.name) or ""
            out.append(f"  {field.name:<{width}}  ({default}) {meaning}".rstrip())
    out += [
        "",
        f"  {'resume':<{width}}  (null) a run directory to continue from its last "
        "intact checkpoint",
        "",
        FOOTER,
    ]
    return "\n".join(out)
