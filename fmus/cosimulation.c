/* ---- lapcam.fmus.cosimulation: FMI 3.0 co-simulation on SUNDIALS CVODE --------------------
 * Inserted into the generated wrapper after its evaluation functions. The co-simulation
 * instance is the model-exchange instance plus a CVODE integrator (BDF, Newton iteration,
 * sparse direct linear solver KLU) whose right-hand side is evaluate() and whose Jacobian is
 * assembled from the generated forward directional derivatives (evaluate_forward()) and, for
 * the dense rows, adjoint ones, into the Jacobian's sparsity pattern: the Newton matrix is the
 * model's exact Jacobian, not a finite-difference one, and KLU factors it on that pattern.
 * Inputs are held constant over a communication step (zero-order hold, as an importer without
 * input derivatives sets them). The integrator keeps its history from one step to the next and
 * restarts (CVodeReInit) whenever an input, a parameter, a state or the time was changed by
 * the importer since the last step: any change of an input is a jump of the right-hand side,
 * across which the BDF history would be wrong.
 */
#if N_ZERO > 0
#error "lapcam co-simulation: models with event indicators are not supported"
#endif
#include <cvode/cvode.h>
#include <nvector/nvector_serial.h>
#include <sunlinsol/sunlinsol_klu.h>
#include <sunmatrix/sunmatrix_sparse.h>
#if SUNDIALS_VERSION_MAJOR != 6
#error "lapcam co-simulation: written for SUNDIALS 6 (CVodeSetErrHandlerFn is gone in 7)"
#endif
/* lapcam: the Jacobian's tables (lapcam.fmus.cosimulation._jacobian_tables) */

#define LAPCAM_N_KNOWN (N_X + N_U + N_P)
typedef struct {
  SUNContext context;
  void* cvode;
  N_Vector y;
  N_Vector atol;
  SUNMatrix jacobian;
  SUNLinearSolver solver;
  double rtol;
  /* states, inputs and parameters and time after the last step: a change means restart */
  double known[LAPCAM_N_KNOWN + 1];
  int started;
  /* the last Jacobian's values, whether they belong to the states CVODE integrates (not to
   * states the importer has set since), and whether the next call may hand them out again */
  double saved_jacobian[LAPCAM_NNZ > 0 ? LAPCAM_NNZ : 1];
  int saved_valid, reuse_jacobian;
  long restarts;
  long counters[6];  /* profiling builds: CVODE's counters summed over restarts */
} lapcam_cs_state;

/* CVODE's counters (steps, right-hand sides, Jacobians, linear setups, error test and Newton
 * failures) summed into s->counters: CVodeReInit sets them to zero */
static void lapcam_cs_count(lapcam_cs_state* s) {
  long n[6] = {0, 0, 0, 0, 0, 0};
  int k;
  CVodeGetNumSteps(s->cvode, &n[0]);
  CVodeGetNumRhsEvals(s->cvode, &n[1]);
  CVodeGetNumJacEvals(s->cvode, &n[2]);
  CVodeGetNumLinSolvSetups(s->cvode, &n[3]);
  CVodeGetNumErrTestFails(s->cvode, &n[4]);
  CVodeGetNumNonlinSolvConvFails(s->cvode, &n[5]);
  for (k = 0; k < 6; ++k) s->counters[k] += n[k];
}

static void lapcam_cs_free(casadi_fmi_memory* m) {
  lapcam_cs_state* s;
  if (!m || !m->cs) return;
  s = (lapcam_cs_state*)m->cs;
#ifdef LAPCAM_CS_STATS
  /* profiling builds only (-DLAPCAM_CS_STATS): the counters on stderr */
  if (s->cvode) {
    lapcam_cs_count(s);
    fprintf(stderr, "lapcam CVODE: %ld steps, %ld rhs, %ld Jacobians, %ld linear setups, %ld "
            "error test fails, %ld Newton fails; %ld restarts\n", s->counters[0],
            s->counters[1], s->counters[2], s->counters[3], s->counters[4], s->counters[5],
            s->restarts);
  }
#endif
  if (s->cvode) CVodeFree(&s->cvode);
  if (s->solver) SUNLinSolFree(s->solver);
  if (s->jacobian) SUNMatDestroy(s->jacobian);
  if (s->y) N_VDestroy(s->y);
  if (s->atol) N_VDestroy(s->atol);
  if (s->context) SUNContext_Free(&s->context);
  free(s);
  m->cs = 0;
}

static void lapcam_cs_tolerance(casadi_fmi_memory* m, fmi3Boolean defined, fmi3Float64 tolerance) {
  lapcam_cs_state* s = (lapcam_cs_state*)m->cs;
  /* The importer's tolerance (1e-6, the co-simulation master's default, when it gives none)
   * is asked of the results; BDF controls the local error, and on the stiff tissue bed the
   * global error grew to 50 x rtol (Plant, gap step: 1.0e-4 N at rtol 1e-6, 7e-9 N at 1e-8,
   * against the master on model exchange at 1e-9), so CVODE runs ten times tighter. */
  if (s) s->rtol = 0.1 * (defined && tolerance > 0 ? tolerance : 1e-6);
}

static int lapcam_cs_rhs(sunrealtype t, N_Vector y, N_Vector ydot, void* user_data) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)user_data;
  const double* x = N_VGetArrayPointer(y);
  double* dx = N_VGetArrayPointer(ydot);
  size_t i;
  m->t = t;
  for (i = 0; i < N_X; ++i) m->v[x_vr[i]] = x[i];
  m->up_to_date = 0;
  /* a failed or non-finite evaluation is recoverable: CVODE retries with a smaller step */
  if (evaluate(m)) return 1;
  m->up_to_date = 1;
  for (i = 0; i < N_X; ++i) dx[i] = m->xdot[i];
  return 0;
}

static int lapcam_cs_jacobian(sunrealtype t, N_Vector y, N_Vector fy, SUNMatrix J,
                              void* user_data, N_Vector tmp1, N_Vector tmp2, N_Vector tmp3) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)user_data;
  lapcam_cs_state* s = (lapcam_cs_state*)m->cs;
  const double* x = N_VGetArrayPointer(y);
  sunindextype* start = SM_INDEXPTRS_S(J);
  sunindextype* row = SM_INDEXVALS_S(J);
  double* data = SM_DATA_S(J);
  size_t i, j, k;
  sunindextype p;
  int c, flag = 0;
  (void)fy; (void)tmp1; (void)tmp2; (void)tmp3;
  /* CVODE zeroes the matrix, pattern included, before each call */
  memcpy(start, lapcam_csc_start, sizeof(lapcam_csc_start));
  memcpy(row, lapcam_csc_row, sizeof(lapcam_csc_row));
  /* CVODE asks for a new Jacobian on the first step after every restart. After a restart on
   * moved inputs only (lapcam_cs_start), the last one was taken at these states a moment ago:
   * a Newton matrix for the modified Newton iteration, whose convergence test stays in force.
   * Should the iteration fail, CVODE asks again and gets a new one. */
  if (s->reuse_jacobian) {
    s->reuse_jacobian = 0;
    memcpy(data, s->saved_jacobian, sizeof(s->saved_jacobian));
    return 0;
  }
  m->t = t;
  for (i = 0; i < N_X; ++i) m->v[x_vr[i]] = x[i];
  m->up_to_date = 0;
  if (evaluate(m)) return 1;
  m->up_to_date = 1;
  /* One forward directional derivative per colour: the columns of a colour share no row of
   * the sparsity pattern (ModelStructure), so seeding them together gives each of their
   * entries exactly (lapcam_colour_*, written by lapcam.fmus.cosimulation). */
  memset(m->d, 0, sizeof(m->d));
  for (c = 0; c < LAPCAM_N_COLOURS && !flag; ++c) {
    for (k = lapcam_colour_start[c]; k < lapcam_colour_start[c + 1]; ++k)
      m->d[x_vr[lapcam_colour_column[k]]] = 1.0;
    flag = evaluate_forward(m);
    for (k = lapcam_colour_start[c]; k < lapcam_colour_start[c + 1]; ++k) {
      j = lapcam_colour_column[k];
      for (p = start[j]; p < start[j + 1]; ++p)
        if (lapcam_csc_kind[p] != 2)
          data[p] = lapcam_csc_kind[p] == 1 ? m->d[xdot_vr[row[p]]] : 0.0;
    }
    memset(m->d, 0, sizeof(m->d));
  }
  /* Rows that depend on (nearly) every state - the contact forces summed over the whole tissue
   * bed - would join every column into one colour: one adjoint derivative each instead. */
  for (k = 0; k < LAPCAM_N_DENSE && !flag; ++k) {
    i = lapcam_dense_row[k];
    m->d[xdot_vr[i]] = 1.0;
    flag = evaluate_adjoint(m);
    for (j = 0; j < N_X; ++j) data[lapcam_dense_position[k * N_X + j]] = m->d[x_vr[j]];
    memset(m->d, 0, sizeof(m->d));
  }
  if (!flag) memcpy(s->saved_jacobian, data, sizeof(s->saved_jacobian));
  s->saved_valid = !flag;
  return flag ? 1 : 0;
}

/* CVodeReInit initialises the linear solver again, and KLU's would order and analyse the
 * pattern and factor from scratch at every restart. The pattern is fixed: after the first
 * analysis a restart keeps it, and KLU refactors on the pivot order it has (falling back to a
 * full factorization when the pivots have gone bad, by its reciprocal condition estimate). */
static int lapcam_klu_initialize(SUNLinearSolver solver) {
  SUNLinearSolverContent_KLU klu = (SUNLinearSolverContent_KLU)solver->content;
  if (!klu->symbolic) return SUNLinSolInitialize_KLU(solver);
  klu->last_flag = SUNLS_SUCCESS;
  return SUNLS_SUCCESS;
}

static void lapcam_cs_error(int code, const char* module, const char* function, char* message,
                            void* user_data) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)user_data;
  lapcam_log(m, code < 0 ? fmi3Error : fmi3Warning,
             code < 0 ? "logStatusError" : "logStatusWarning",
             "%s %s (flag %d): %s", module, function, code, message);
}

static void lapcam_cs_knowns(const casadi_fmi_memory* m, double* out) {
  size_t i, k = 0;
  for (i = 0; i < N_X; ++i) out[k++] = m->v[x_vr[i]];
  for (i = 0; i < N_U; ++i) out[k++] = m->v[u_vr[i]];
  for (i = 0; i < N_P; ++i) out[k++] = m->v[p_vr[i]];
  out[k] = m->t;
}

/* Whether the importer changed a state, input or parameter (or the time) since the last step:
 * any change beyond rounding (an importer that interpolates a constant input, FMPy, sets it a
 * few units in the last place apart from step to step) restarts the integrator. An input that
 * moves at every communication point (a ramp, or another FMU's output on a fine grid) is a
 * jump of the right-hand side at every point: BDF steps across it on a history that belongs to
 * the old input fail their error test and shrink to the kink, which costs far more than a
 * restart (a Jacobian and an order-1 step on the sparse factorization). */
static int lapcam_cs_differs(const double* now, const double* before, size_t k) {
  return fabs(now[k] - before[k]) > 1e-12 * (fabs(now[k]) + fabs(before[k])) +
                                    (k == LAPCAM_N_KNOWN ? 1e-12 : 0.0);
}

static int lapcam_cs_changed(const double* now, const double* before) {
  size_t k;
  for (k = 0; k <= LAPCAM_N_KNOWN; ++k)
    if (lapcam_cs_differs(now, before, k)) return 1;
  return 0;
}

/* Whether only inputs changed: the states are where CVODE left them, and its last step size
 * is a sound first step after the restart (the error test of the order-1 step checks it). */
static int lapcam_cs_inputs_only(const double* now, const double* before) {
  size_t k;
  for (k = 0; k <= LAPCAM_N_KNOWN; ++k)
    if ((k < N_X || k >= N_X + N_U) && lapcam_cs_differs(now, before, k)) return 0;
  return 1;
}

/* CVODE created on the first step, (re)started when the importer changed anything */
static int lapcam_cs_start(casadi_fmi_memory* m, lapcam_cs_state* s) {
  double now[LAPCAM_N_KNOWN + 1];
  double* y;
  size_t i;
  int flag = 0;
  lapcam_cs_knowns(m, now);
  if (s->started && !lapcam_cs_changed(now, s->known)) return 0;
  y = N_VGetArrayPointer(s->y);
  for (i = 0; i < N_X; ++i) y[i] = m->v[x_vr[i]];
  if (!s->cvode) {
    double* atol = N_VGetArrayPointer(s->atol);
    /* absolute tolerance rtol x nominal per state, as the co-simulation master uses */
    for (i = 0; i < N_X; ++i) atol[i] = s->rtol * lapcam_x_nominal[i];
    s->cvode = CVodeCreate(CV_BDF, s->context);
    if (!s->cvode) return -1;
    flag = CVodeSetErrHandlerFn(s->cvode, lapcam_cs_error, m);
    if (!flag) flag = CVodeInit(s->cvode, lapcam_cs_rhs, m->t, s->y);
    if (!flag) flag = CVodeSVtolerances(s->cvode, s->rtol, s->atol);
    if (!flag) flag = CVodeSetUserData(s->cvode, m);
    if (!flag) flag = CVodeSetLinearSolver(s->cvode, s->solver, s->jacobian);
    if (!flag) flag = CVodeSetJacFn(s->cvode, lapcam_cs_jacobian);
    if (!flag) flag = CVodeSetMaxNumSteps(s->cvode, 100000);
  } else {
    sunrealtype h = 0.0;  /* 0: CVODE estimates the first step */
    if (lapcam_cs_inputs_only(now, s->known)) flag = CVodeGetCurrentStep(s->cvode, &h);
    else s->saved_valid = 0;
    s->reuse_jacobian = s->saved_valid;
    if (!flag) flag = CVodeSetInitStep(s->cvode, h);
    lapcam_cs_count(s);
    if (!flag) flag = CVodeReInit(s->cvode, m->t, s->y);
    ++s->restarts;
  }
  s->started = !flag;
  return flag;
}

static fmi3Status lapcam_cs_do_step(casadi_fmi_memory* m, double t0, double h,
                                    fmi3Float64* last) {
  lapcam_cs_state* s = (lapcam_cs_state*)m->cs;
  double t_end = t0 + h, t_reached = t0;
  const double* y;
  size_t i;
  int flag;
  *last = m->t;
  if (!s) {
    lapcam_log(m, fmi3Error, "logStatusError",
               "fmi3DoStep: this instance was not instantiated for co-simulation");
    return fmi3Error;
  }
  if (!(h > 0) || fabs(t0 - m->t) > 1e-9 * (1.0 + fabs(t0))) {
    lapcam_log(m, fmi3Error, "logStatusError",
               "fmi3DoStep: communication point %.17g with step %.17g; the FMU is at t = %.17g",
               t0, h, m->t);
    return fmi3Error;
  }
  m->t = t0;
  if (N_X > 0) {
    if (lapcam_cs_start(m, s)) {
      lapcam_log(m, fmi3Error, "logStatusError", "fmi3DoStep: CVODE setup failed at t = %.17g", t0);
      return fmi3Error;
    }
    flag = CVodeSetStopTime(s->cvode, t_end);
    if (flag == CV_SUCCESS) flag = CVode(s->cvode, t_end, s->y, &t_reached, CV_NORMAL);
    y = N_VGetArrayPointer(s->y);
    for (i = 0; i < N_X; ++i) m->v[x_vr[i]] = y[i];
    m->t = flag < 0 ? t_reached : t_end;
    m->up_to_date = 0;
    if (flag < 0) {
      *last = t_reached;
      lapcam_log(m, fmi3Error, "logStatusError",
                 "fmi3DoStep: CVODE failed (flag %d) at t = %.17g in the step [%.17g, %.17g]",
                 flag, t_reached, t0, t_end);
      return fmi3Error;
    }
  } else {
    m->t = t_end;
    m->up_to_date = 0;
  }
  lapcam_cs_knowns(m, s->known);
  *last = m->t;
  return fmi3OK;
}

FMI3_Export fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName,
    fmi3String instantiationToken,
    fmi3String resourcePath,
    fmi3Boolean visible,
    fmi3Boolean loggingOn,
    fmi3Boolean eventModeUsed,
    fmi3Boolean earlyReturnAllowed,
    const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables,
    fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage,
    fmi3IntermediateUpdateCallback intermediateUpdate) {
  casadi_fmi_memory* m;
  lapcam_cs_state* s;
  (void)eventModeUsed; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
  (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
  if (!instantiationToken || strcmp(instantiationToken, lapcam_token) != 0) {
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
        "fmi3InstantiateCoSimulation: wrong instantiationToken (not this FMU's)");
    return 0;
  }
  m = (casadi_fmi_memory*)fmi3InstantiateModelExchange(instanceName, instantiationToken,
      resourcePath, visible, loggingOn, instanceEnvironment, logMessage);
  if (!m) return 0;
  s = (lapcam_cs_state*)calloc(1, sizeof(lapcam_cs_state));
  m->cs = s;
  if (!s || SUNContext_Create(NULL, &s->context)) {
    lapcam_log(m, fmi3Error, "logStatusError", "fmi3InstantiateCoSimulation: out of memory");
    fmi3FreeInstance(m);
    return 0;
  }
  s->rtol = 1e-6;
  /* at least one element: SUNDIALS refuses empty vectors, and a state-less model skips CVODE */
  s->y = N_VNew_Serial(N_X > 0 ? N_X : 1, s->context);
  s->atol = N_VNew_Serial(N_X > 0 ? N_X : 1, s->context);
  s->jacobian = SUNSparseMatrix(N_X > 0 ? N_X : 1, N_X > 0 ? N_X : 1, LAPCAM_NNZ > 0 ? LAPCAM_NNZ : 1, CSC_MAT,
                                s->context);
  s->solver = s->y && s->jacobian ? SUNLinSol_KLU(s->y, s->jacobian, s->context) : 0;
  if (s->solver) s->solver->ops->initialize = lapcam_klu_initialize;
  if (!s->y || !s->atol || !s->jacobian || !s->solver) {
    lapcam_log(m, fmi3Error, "logStatusError", "fmi3InstantiateCoSimulation: SUNDIALS setup failed");
    fmi3FreeInstance(m);
    return 0;
  }
  return m;
}

FMI3_Export fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
  (void)instance;
  return fmi3OK;
}

FMI3_Export fmi3Status fmi3DoStep(fmi3Instance instance,
    fmi3Float64 currentCommunicationPoint,
    fmi3Float64 communicationStepSize,
    fmi3Boolean noSetFMUStatePriorToCurrentPoint,
    fmi3Boolean* eventHandlingNeeded,
    fmi3Boolean* terminateSimulation,
    fmi3Boolean* earlyReturn,
    fmi3Float64* lastSuccessfulTime) {
  fmi3Float64 last;
  fmi3Status status;
  (void)noSetFMUStatePriorToCurrentPoint;
  status = lapcam_cs_do_step((casadi_fmi_memory*)instance, currentCommunicationPoint,
                             communicationStepSize, &last);
  if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
  if (terminateSimulation) *terminateSimulation = fmi3False;
  if (earlyReturn) *earlyReturn = fmi3False;
  if (lastSuccessfulTime) *lastSuccessfulTime = last;
  return status;
}
/* ------------------------------------------------------------------------------------------ */
