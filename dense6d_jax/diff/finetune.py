"""Policy fine-tuning through the rollout: Adam on a behaviour-cloned network's parameters, ascending the pour's
smooth surrogate backpropagated through a batch of closed-loop rollouts with the network in the loop.

What carries a gradient: the surrogate of each episode's final state -> the simulator (the env's
`PBFParams.gradient` mode, `jax.checkpoint` per policy step, the state's cotangent clipped per step) -> every
step's action -> the network's parameters. What is held fixed: the observation. Each step's point cloud is
computed from the state under `stop_gradient` and enters the network as a constant, so the gradient does not
follow how an action changes the clouds the policy sees later (the feedback of the closed loop): the rollout
is closed loop forwards and open loop backwards. Differentiating the cloud too would pass the gradient through
the observation's subsampling (a random top-k, piecewise constant) and through the backbone's indices (FPS,
ball query: integers), which carry no useful derivative. The network's non-parameter state (`model_state`) and
the head's test-time draws are held fixed as well.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dense6d_jax.diff import rollout as rollout_lib
from dense6d_jax.envs.pour_water import surrogate


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
  """iterations: Adam steps, each on one batch of ``batch`` training configurations (taken in turn).
  learning_rate: Adam's step on the parameters. temperature (m) / spill_weight: the surrogate's. max_cotangent:
  the per-step cotangent clip of the state (`diff.replay`; 0 = none). max_grad_norm: the parameters' gradient is
  clipped to this global norm before Adam (0 = none). checkpoint: rematerialise each policy step."""
  iterations: int = 4
  batch: int = 4
  learning_rate: float = 1e-4  # the paper's behaviour-cloning learning rate; not tuned
  temperature: float = surrogate.DEFAULT_TEMPERATURE
  spill_weight: float = 0.0
  max_cotangent: float = 1.0
  max_grad_norm: float = 1.0
  checkpoint: bool = True

  def validate(self) -> "FinetuneConfig":
    checks = {"iterations": self.iterations >= 0, "batch": self.batch >= 1, "learning_rate": self.learning_rate > 0,
              "temperature": self.temperature > 0, "spill_weight": self.spill_weight >= 0,
              "max_cotangent": self.max_cotangent >= 0, "max_grad_norm": self.max_grad_norm >= 0}
    for name, ok in checks.items():
      if not ok:
        raise ValueError(f"FinetuneConfig.{name}={getattr(self, name)!r} is out of range")
    return self


def policy_objective(env, policy_fn, variables, state0, key: jax.Array, num_steps: int, config: FinetuneConfig):
  """(surrogate of the final state (), aux) of one closed-loop episode from ``state0`` with ``policy_fn(variables,
  env_state, key) -> action (6,)`` in the loop (`evaluate.make_policy_fn`), the observation held fixed (module
  docstring). aux: {"final": the env's real final metrics, "smooth": the surrogate's parts}."""
  step = rollout_lib.clipped_step(env, config.max_cotangent)

  def policy_step(variables, st, k):
    action = policy_fn(variables, jax.lax.stop_gradient(st), k)  # the cloud is a constant input
    return step(st, action)

  if config.checkpoint:
    policy_step = jax.checkpoint(policy_step)

  def body(st, k):
    return policy_step(variables, st, k), None

  final, _ = jax.lax.scan(body, state0, jax.random.split(key, num_steps))
  smooth = surrogate.smooth_metrics(env, final, config.temperature)
  value = smooth["performance"] - config.spill_weight * smooth["spilled"]
  return value, {"final": final.metrics, "smooth": smooth}


def make_update(env, policy_fn, num_steps: int, config: FinetuneConfig):
  """(tx, update): ``update(variables, opt_state, states0 (batched, B), keys (B,)) -> (variables', opt_state',
  info)``, one Adam step on ``variables["params"]`` ascending the batch's mean surrogate; info: the batch's
  surrogate and real final metrics before the step (each (B,)) and the gradient's global norm. Pure; jit it."""
  config.validate()
  rollout_lib.check_differentiable(env)
  tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm) if config.max_grad_norm else optax.identity(),
                   optax.adam(config.learning_rate))

  def loss(params, rest, states0, keys):
    variables = {"params": params, **rest}
    v, aux = jax.vmap(lambda s, k: policy_objective(env, policy_fn, variables, s, k, num_steps, config))(states0, keys)
    return -jnp.mean(v), (v, aux)

  def update(variables, opt_state, states0, keys):
    params, rest = variables["params"], {k: v for k, v in variables.items() if k != "params"}
    (_, (v, aux)), g = jax.value_and_grad(loss, has_aux=True)(params, rest, states0, keys)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(g)]))
    g = jax.tree.map(lambda x: jnp.where(finite, x, 0.0), g)  # a non-finite gradient moves nothing
    upd, new_opt = tx.update(g, opt_state, params)
    params = optax.apply_updates(params, upd)
    info = {"objective": v, **{k: aux["final"][k] for k in ("performance", "spilled", "success")},
            "grad_norm": optax.global_norm(g), "finite": finite}
    return {"params": params, **rest}, new_opt, info

  return tx, update


def finetune(env, policy_fn, variables, train_states0, num_steps: int, config: FinetuneConfig, key: jax.Array,
             log: Callable[[str], None] | None = print, compiled=None) -> dict:
  """Fine-tunes ``variables`` on the batched reset states ``train_states0`` (leading dim M >= config.batch):
  iteration i takes the configurations i*B .. i*B+B-1 (mod M). Returns {"variables": the fine-tuned ones,
  "history": {name: (iterations, B) or (iterations,)}, "compile_s", "run_s", "compiled"}. ``compiled``: the
  "compiled" of an earlier call with the same env, policy_fn, num_steps, config and shapes (e.g. another seed's
  parameters), to skip the compile (0 s then)."""
  config.validate()
  m = jax.tree.leaves(train_states0)[0].shape[0]
  if m < config.batch:
    raise ValueError(f"finetune: {m} training configurations for a batch of {config.batch}")
  tx, update = make_update(env, policy_fn, num_steps, config)
  opt_state = tx.init(variables["params"])
  step = jax.jit(update)
  take = lambda i: jax.tree.map(lambda x: x[(np.arange(config.batch) + i * config.batch) % m], train_states0)
  t0 = time.perf_counter()
  if compiled is None:
    compiled = step.lower(variables, opt_state, take(0), jax.random.split(key, config.batch)).compile()
  compile_s = time.perf_counter() - t0
  infos = []
  t0 = time.perf_counter()
  for i in range(config.iterations):
    keys = jax.random.split(jax.random.fold_in(key, i), config.batch)
    variables, opt_state, info = compiled(variables, opt_state, take(i), keys)
    info = jax.device_get(info)
    infos.append(info)
    if log:
      log(f"[finetune] iteration {i + 1}/{config.iterations}: batch surrogate {np.mean(info['objective']):.4f}, "
          f"performance {np.mean(info['performance']):.3f}, |grad| {float(info['grad_norm']):.3g}"
          f"{'' if info['finite'] else ' (non-finite: skipped)'}, {time.perf_counter() - t0:.0f} s")
  history: dict[str, Any] = {k: np.stack([np.asarray(i[k]) for i in infos]) if infos else np.zeros((0,))
                             for k in ("objective", "performance", "spilled", "success", "grad_norm", "finite")}
  return {"variables": variables, "history": history, "compile_s": compile_s, "run_s": time.perf_counter() - t0,
          "compiled": compiled}
