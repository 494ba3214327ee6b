/* The control law of hrg_firmware: eq. 15 PI loops (Pi & Bang 2013) as docs/firmware.md section 3 states
 * them, pure (no bus), C99.
 *
 *     f_as = +K_E [ (E - E_cmd)    + i_E  / (2 tau_E) ]        amplitude
 *     f_qc = -K_Q [ (Q - Q_cmd)    + i_Q  / (2 tau_Q) ]        quadrature
 *     f_qs = +K_Q [ (th - th_cmd)  + i_th / (2 tau_Q) ]        pattern-angle hold (the quadrature gains)
 *     NcoFreqOffset [Hz] = -K_Li [ Li + i_Li / (2 tau_Li) ] / (2 pi)      PLL
 *
 * i the forward sum of e dt (cycle k's command uses cycle k's error), th the pattern angle tracked
 * continuously (the branch nearest the previous value), the forces rotated into x/y by th.
 *
 * Start-up gain (optional): for the first startup_cycles cycles K_E and K_Q (so the theta-hold too) are
 * multiplied by startup_gain; at the first sample after them the integrators are scaled once,
 * i -> r i + 2 tau e (r - 1), which leaves that cycle's command what the start-up gains would have given
 * (bumpless), and Table 1 runs from there.
 *
 * The arithmetic is written in the order of the reference controller (controller/loops.py, step(), with
 * the estimators and compensation off), operation for operation, so that both give the same doubles.
 */
#ifndef HRG_CONTROL_H
#define HRG_CONTROL_H

#include <math.h>

#define HRG_PI 3.14159265358979323846
#define HRG_TWO_PI (2.0 * HRG_PI)

typedef struct {
    double dt;                       /* control cycle [s] */
    double E_cmd, Q_cmd, theta_cmd;  /* commands; theta_cmd [rad] */
    int theta_hold;                  /* pattern-angle PI loop on f_qs */
    double K_E, tau_E, K_Q, tau_Q, K_Li, tau_Li;
    double startup_gain;             /* r; 1: no start-up stage */
    long startup_cycles;             /* samples run at r x K_E, r x K_Q */
    double angular_gain;             /* k of the angle readout -theta/k */
} hrg_ctl_params;

typedef struct {
    double i_E, i_Q, i_Li, i_th;     /* integrals (forward sums of e dt) */
    double theta;                    /* tracked pattern angle [rad] */
    unsigned long cycles;            /* cycles elapsed: the cycle index of the next sample */
    int handed_over;                 /* the start-up stage's hand-over has happened */
} hrg_ctl_state;

typedef struct {
    double E, Q, Li, theta, dphi;    /* slow variables of the sample; theta continuous [rad] */
    double f_as, f_qc, f_qs;         /* pattern-frame forces */
} hrg_ctl_readout;

typedef struct {
    double fxc, fxs, fyc, fys;       /* forcer amplitudes [displacement unit / s^2] */
    double nco_hz;                   /* NcoFreqOffset [Hz] */
} hrg_ctl_out;

/* Table 1 of Pi & Bang (2013), the README's scenario defaults. */
static inline void hrg_ctl_defaults(hrg_ctl_params *p, double cycle_hz)
{
    p->dt = 1.0 / cycle_hz;
    p->E_cmd = 0.1;
    p->Q_cmd = 0.01;
    p->theta_cmd = 0.0;
    p->theta_hold = 1;
    p->K_E = 2e5;
    p->tau_E = 1.7;
    p->K_Q = 2e5;
    p->tau_Q = 1.7;
    p->K_Li = 5e3;
    p->tau_Li = 1.7;
    p->startup_gain = 1.0;
    p->startup_cycles = 0;
    p->angular_gain = 0.3;
}

static inline void hrg_ctl_init(hrg_ctl_state *s)
{
    s->i_E = s->i_Q = s->i_Li = s->i_th = 0.0;
    s->theta = 0.0;
    s->cycles = 0;
    s->handed_over = 0;
}

/* x mod y with the sign of y (Python's float %). */
static inline double hrg_pymod(double x, double y)
{
    double m = fmod(x, y);
    if (m != 0.0) {
        if ((y < 0.0) != (m < 0.0))
            m += y;
    } else {
        m = copysign(0.0, y);
    }
    return m;
}

/* The branch of raw (defined mod pi) nearest to previous. */
static inline double hrg_track_angle(double raw, double previous)
{
    return previous + hrg_pymod(raw - previous + 0.5 * HRG_PI, HRG_PI) - 0.5 * HRG_PI;
}

/* The slow variables of one pickoff sample (docs/firmware.md section 3); theta tracked from s->theta. */
static inline void hrg_ctl_measure(const hrg_ctl_state *s, double cx, double sx, double cy, double sy,
                                   hrg_ctl_readout *r)
{
    double E = cx * cx + sx * sx + cy * cy + sy * sy;
    double Q = 2.0 * (cx * sy - cy * sx);
    double R = cx * cx + sx * sx - cy * cy - sy * sy;
    double S = 2.0 * (cx * cy + sx * sy);
    double Lr = cx * cx + cy * cy - sx * sx - sy * sy;
    double Li = 2.0 * (cx * sx + cy * sy);
    double raw = 0.5 * atan2(S, R);
    r->E = E;
    r->Q = Q;
    r->Li = Li;
    r->theta = s->cycles == 0 ? raw : hrg_track_angle(raw, s->theta);
    r->dphi = 0.5 * atan2(Li, Lr);
}

/* One control cycle from the measured slow variables r (E, Q, Li, theta): integrators, forces, NCO.
 * steps: the cycles since the last sample (1; more when frames were lost: integrated over all of them). */
static inline void hrg_ctl_law(const hrg_ctl_params *p, hrg_ctl_state *s, hrg_ctl_readout *r, unsigned steps,
                               hrg_ctl_out *o)
{
    const double dt = p->dt * (double)steps;
    const unsigned long k = s->cycles + steps - 1u;   /* this sample's cycle */
    double K_E = p->K_E, tau_E = p->tau_E, K_Q = p->K_Q, tau_Q = p->tau_Q;
    double i_E = s->i_E, i_Q = s->i_Q, i_th = s->i_th;
    double e_E = r->E - p->E_cmd, e_Q = r->Q - p->Q_cmd, e_th = r->theta - p->theta_cmd;
    if (p->startup_gain != 1.0) {
        double g = p->startup_gain;
        if ((long)k < p->startup_cycles) {
            K_E = K_E * g;
            K_Q = K_Q * g;
        } else if (!s->handed_over && p->startup_cycles > 0) {
            /* the hand-over, once: the same command this cycle with the Table-1 gains */
            s->handed_over = 1;
            i_E = g * i_E + 2.0 * tau_E * e_E * (g - 1.0);
            i_Q = g * i_Q + 2.0 * tau_Q * e_Q * (g - 1.0);
            i_th = g * i_th + 2.0 * tau_Q * e_th * (g - 1.0);
        }
    }
    i_E = i_E + e_E * dt;
    double f_as = K_E * (e_E + i_E / (2.0 * tau_E));
    i_Q = i_Q + e_Q * dt;
    double f_qc = -(K_Q * (e_Q + i_Q / (2.0 * tau_Q)));
    double f_qs = 0.0;
    if (p->theta_hold) {
        i_th = i_th + e_th * dt;
        f_qs = K_Q * (e_th + i_th / (2.0 * tau_Q));
    }
    double e_Li = r->Li - 0.0;
    double i_Li = s->i_Li + e_Li * dt;
    double nco_hz = -(p->K_Li * (e_Li + i_Li / (2.0 * p->tau_Li))) / HRG_TWO_PI;

    double c = cos(r->theta), sn = sin(r->theta);
    o->fxc = -sn * f_qc;
    o->fxs = c * f_as - sn * f_qs;
    o->fyc = c * f_qc;
    o->fys = sn * f_as + c * f_qs;
    o->nco_hz = nco_hz;

    r->f_as = f_as;
    r->f_qc = f_qc;
    r->f_qs = f_qs;
    s->i_E = i_E;
    s->i_Q = i_Q;
    s->i_th = i_th;
    s->i_Li = i_Li;
    s->theta = r->theta;
    s->cycles = k + 1u;
}

/* measure + law: one control step on one pickoff sample. */
static inline void hrg_ctl_step(const hrg_ctl_params *p, hrg_ctl_state *s, double cx, double sx, double cy,
                                double sy, unsigned steps, hrg_ctl_readout *r, hrg_ctl_out *o)
{
    hrg_ctl_measure(s, cx, sx, cy, sy, r);
    hrg_ctl_law(p, s, r, steps, o);
}

#endif
