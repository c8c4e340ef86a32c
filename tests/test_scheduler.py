import pytest
import torch

from el3dd_core.diffusion.losses import dda_loss
from el3dd_core.diffusion.scheduler import NoiseScheduler, SchedulerConfig

diffusers = pytest.importorskip("diffusers")

CASES = [(kind, sched, pred, clip, train, infer)
         for kind in ("ddpm", "ddim")
         for sched in ("linear", "scaled_linear", "squaredcos_cap_v2")
         for pred in ("epsilon", "sample")
         for clip in (True, False)
         for train, infer in ((25, 25), (100, 10))]


def _reference(kind, sched, pred, clip, train):
    cls = diffusers.DDPMScheduler if kind == "ddpm" else diffusers.DDIMScheduler
    kw = dict(num_train_timesteps=train, beta_start=1e-4, beta_end=0.02, beta_schedule=sched, prediction_type=pred,
              clip_sample=clip, timestep_spacing="leading")
    if kind == "ddpm":
        kw["variance_type"] = "fixed_small"
    return cls(**kw)


@pytest.mark.parametrize("kind,sched,pred,clip,train,infer", CASES)
def test_parity_with_diffusers(kind, sched, pred, clip, train, infer):
    ref = _reference(kind, sched, pred, clip, train)
    ours = NoiseScheduler(SchedulerConfig(kind=kind, num_train_timesteps=train, beta_schedule=sched, prediction_type=pred,
                                          clip_sample_range=1.0 if clip else None))
    torch.testing.assert_close(ours.alphas_cumprod, ref.alphas_cumprod, atol=1e-7, rtol=0)
    ref.set_timesteps(infer)
    ours.set_timesteps(infer)
    assert ours.timesteps.tolist() == ref.timesteps.tolist()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 19, 9, generator=g)
    x_ref = x.clone()
    model = torch.nn.Linear(9, 9)
    torch.manual_seed(1)
    for t in ours.timesteps:
        with torch.no_grad():
            out = model(x) * 0.5
            out_ref = model(x_ref) * 0.5
        x = ours.step(out, int(t), x, generator=torch.Generator().manual_seed(int(t)))
        x_ref = ref.step(out_ref, t, x_ref, generator=torch.Generator().manual_seed(int(t))).prev_sample
        torch.testing.assert_close(x, x_ref, atol=1e-6, rtol=1e-6)
    t = torch.tensor([0, train // 2, train - 1])
    x0, noise = torch.randn(3, 19, 9), torch.randn(3, 19, 9)
    torch.testing.assert_close(ours.add_noise(x0, noise, t), ref.add_noise(x0, noise, t), atol=1e-6, rtol=1e-6)


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="beta_schedule"):
        SchedulerConfig(beta_schedule="cosine")
    with pytest.raises(ValueError, match="kind"):
        SchedulerConfig(kind="dpm")
    with pytest.raises(ValueError, match="inference steps"):
        NoiseScheduler().set_timesteps(50)


def test_ddim_recovers_x0_with_a_perfect_denoiser():
    s = NoiseScheduler(SchedulerConfig(kind="ddim", num_train_timesteps=100, beta_schedule="squaredcos_cap_v2"))
    s.set_timesteps(10)
    x0 = torch.rand(2, 19, 9) * 1.6 - 0.8
    noise = torch.randn_like(x0)
    x = s.add_noise(x0, noise, torch.tensor([99, 99]))
    for t in s.timesteps:  # the true noise of x_t under a deterministic path is recomputed each step
        a = s.alphas_cumprod[int(t)]
        eps = (x - a.sqrt() * x0) / (1 - a).sqrt()
        x = s.step(eps, int(t), x)
    torch.testing.assert_close(x, x0, atol=1e-4, rtol=0)


def test_dda_loss_weights():
    z = torch.zeros(2, 19, 3)
    out = dda_loss(z + 1, z, torch.zeros(2, 19, 6), torch.ones(2, 19, 6), torch.zeros(2, 19, 1), torch.ones(2, 19, 1))
    assert out["loss"].item() == pytest.approx(30 + 10 + torch.log(torch.tensor(2.0)).item(), rel=1e-6)
