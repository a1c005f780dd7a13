/*
 * Native 1 kHz tick loop of PassiveMaze-v0: the same law, tank and checks as
 * maze/ticks.py::TickLoop._run_python and passivity/tank.py, without returning to Python per
 * tick.
 * The Python code is the reference; tests hold the two equal.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <mujoco/mujoco.h>

typedef struct {
  /* tank */
  double energy, e_up, e_low, edot_low;
  int filter;
  /* gains of this decision: commanded (c) and held (h), 6x6 row-major */
  double k6c[36], d6c[36], k6h[36], d6h[36];
  int same;
  double nd[49];  /* null-space damping matrix */
  double x_des[3], rd[9];
  double torque_limit[7];
  double force_limit2;
  int enforce_f, enforce_t, enforce_q;
  int tip, tool_body, ft_site, force_adr;
  double tool_mass, dt;
  /* outputs */
  double force_max2, flow_min, alpha_min, work;
  int interventions, ticks, viol_f, viol_t, viol_q, switched;
  /* the last tick's tank decision (EnergyTank.last) */
  double last_alpha, last_alpha_flow, last_flow;
  int last_hold, last_budget, last_flowv, last_intervened;
  /* per-tick trace (NULL: none) */
  double *tr_qvel, *tr_tau, *tr_energy, *tr_power, *tr_alpha;
  /* output: energy the spring returned above e_up (EnergyTank.overflow); appended last so that
     the fields before it keep their offsets */
  double overflow;
} Kernel;

static void matvec6(const double* a, const double* x, double* y) {
  for (int i = 0; i < 6; i++) {
    const double* r = a + 6 * i;
    y[i] = r[0] * x[0] + r[1] * x[1] + r[2] * x[2] + r[3] * x[3] + r[4] * x[4] + r[5] * x[5];
  }
}

static double dot6(const double* a, const double* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4] + a[5] * b[5];
}

int run_ticks(const mjModel* m, mjData* d, Kernel* k, int n) {
  const int nv = m->nv;
  double* jac = (double*)malloc(sizeof(double) * 6 * nv);
  if (!jac) return -1;
  double err[6], eta[6], wc[6], wh[6], dw[6], w[6], tau[7], acc[6], f[3];
  const double* x = d->site_xpos + 3 * k->tip;
  const double* rot = d->site_xmat + 9 * k->tip;
  const double* ft_rot = d->site_xmat + 9 * k->ft_site;
  k->force_max2 = 0.0;
  k->flow_min = INFINITY;
  k->alpha_min = 1.0;
  k->work = 0.0;
  k->overflow = 0.0;
  k->interventions = 0;
  k->ticks = 0;
  k->viol_f = k->viol_t = k->viol_q = 0;
  k->switched = 0;
  for (int i = 0; i < n; i++) {
    mj_jacSite(m, d, jac, jac + 3 * nv, k->tip);
    const double* qvel = d->qvel;
    for (int r = 0; r < 6; r++) {
      double s = 0.0;
      for (int c = 0; c < 7; c++) s += jac[r * nv + c] * qvel[c];
      eta[r] = s;
    }
    /* rr = rd R^T; orientation error = vee(skew(rr)) */
    double rr[9];
    for (int a = 0; a < 3; a++)
      for (int b = 0; b < 3; b++)
        rr[3 * a + b] = k->rd[3 * a] * rot[3 * b] + k->rd[3 * a + 1] * rot[3 * b + 1] +
                        k->rd[3 * a + 2] * rot[3 * b + 2];
    err[0] = k->x_des[0] - x[0];
    err[1] = k->x_des[1] - x[1];
    err[2] = k->x_des[2] - x[2];
    err[3] = 0.5 * (rr[7] - rr[5]);
    err[4] = 0.5 * (rr[2] - rr[6]);
    err[5] = 0.5 * (rr[3] - rr[1]);
    matvec6(k->k6c, err, wc);
    double p_cmd = dot6(wc, eta), p_hold = p_cmd;
    if (!k->same) {
      matvec6(k->k6h, err, wh);
      p_hold = dot6(wh, eta);
    }
    /* tank tick: passivity/tank.py EnergyTank.tick */
    double e = k->energy, dt = k->dt;
    double flow_cmd = -p_cmd;
    int budget = e + flow_cmd * dt <= k->e_low;
    int flowv = flow_cmd < k->edot_low;
    int hold = 0, intervened = 0;
    double alpha = 1.0, alpha_flow = 1.0, flow_app;
    if (!k->filter) {
      flow_app = flow_cmd;
      double e_next = e + flow_cmd * dt;
      if (e_next > k->e_up) {
        k->overflow += e_next - k->e_up;
        e_next = k->e_up;
      }
      k->energy = e_next;
    } else {
      double flow = flow_cmd;
      if (budget && p_hold < p_cmd) {
        hold = 1;
        flow = -p_hold;
      }
      alpha = flow < k->edot_low ? k->edot_low / flow : 1.0;
      alpha_flow = alpha;
      double de = alpha * flow * dt, e_next;
      if (e + de < k->e_low) {
        double room = e - k->e_low;
        alpha = room > 0.0 ? alpha * (room / -de) : 0.0;
        de = alpha * flow * dt;
        e_next = fmax(e + de, k->e_low);
      } else {
        e_next = e + de;
      }
      flow_app = alpha * flow;
      intervened = hold || alpha < 1.0;
      budget = e_next < k->e_low;
      flowv = flow_app < k->edot_low - 1e-9 * (1.0 - k->edot_low);
      if (e_next > k->e_up) {
        k->overflow += e_next - k->e_up;
        e_next = k->e_up;
      }
      k->energy = e_next;
    }
    const double* wsel = wc;
    const double* dsel = k->d6c;
    double p_app = p_cmd;
    if (hold) {
      wsel = wh;
      dsel = k->d6h;
      p_app = p_hold;
    } else if (!k->same) {
      memcpy(k->k6h, k->k6c, sizeof(k->k6c));
      memcpy(k->d6h, k->d6c, sizeof(k->d6c));
      k->same = 1;
      k->switched = 1;
    }
    matvec6(dsel, eta, dw);
    for (int r = 0; r < 6; r++) w[r] = alpha * wsel[r] - alpha_flow * dw[r];
    for (int c = 0; c < 7; c++) {
      double s = 0.0;
      for (int r = 0; r < 6; r++) s += jac[r * nv + c] * w[r];
      const double* nr = k->nd + 7 * c;
      for (int j = 0; j < 7; j++) s -= nr[j] * qvel[j];
      double lim = k->torque_limit[c];
      tau[c] = s < -lim ? -lim : (s > lim ? lim : s);
      d->ctrl[c] = tau[c];
    }
    if (k->tr_qvel) {
      memcpy(k->tr_qvel + 7 * i, qvel, 7 * sizeof(double));
      memcpy(k->tr_tau + 7 * i, tau, 7 * sizeof(double));
      k->tr_power[i] = alpha * p_app;
      k->tr_alpha[i] = alpha;
    }
    mj_step(m, d);
    if (k->tr_energy) k->tr_energy[i] = k->energy;
    /* force check: external force = m a_c (proper acceleration) - R f_sensor */
    mj_objectAcceleration(m, d, mjOBJ_BODY, k->tool_body, acc, 0);
    const double* fs = d->sensordata + k->force_adr;
    double f2 = 0.0;
    for (int a = 0; a < 3; a++) {
      f[a] = k->tool_mass * acc[3 + a] -
             (ft_rot[3 * a] * fs[0] + ft_rot[3 * a + 1] * fs[1] + ft_rot[3 * a + 2] * fs[2]);
      f2 += f[a] * f[a];
    }
    k->ticks = i + 1;
    k->last_alpha = alpha;
    k->last_alpha_flow = alpha_flow;
    k->last_flow = flow_app;
    k->last_hold = hold;
    k->last_budget = budget;
    k->last_flowv = flowv;
    k->last_intervened = intervened;
    if (f2 > k->force_max2) k->force_max2 = f2;
    if (flow_app < k->flow_min) k->flow_min = flow_app;
    if (alpha < k->alpha_min) k->alpha_min = alpha;
    k->work -= flow_app * dt;
    k->interventions += intervened;
    int vf = f2 > k->force_limit2;
    k->viol_f |= vf;
    k->viol_t |= budget;
    k->viol_q |= flowv;
    if ((vf && k->enforce_f) || (budget && k->enforce_t) || (flowv && k->enforce_q)) break;
  }
  free(jac);
  return 0;
}
