// fix parscale: couple a running LIGGGHTS 3.8 to a parscale server from inside its time loop.
//
// Built at first use by parscale.client.liggghts_native against Debian's libliggghts-dev
// (g++, headers under /usr/include/liggghts, Open MPI's mpi.h) and loaded with ctypes into
// the process that opens LIGGGHTS through its library interface. parscale_register() adds
// the fix styles "parscale" and "couple/pascal" (ParScale's name) to the instance's style
// table, so the user's input script creates the fix with one line:
//
//     fix ID all parscale couple_every N
//
// The fix does the per-step work in C++ (accumulating each atom's contact heat, heat
// source and fluid terms over the coupling interval in per-atom properties, which migrate
// with the atoms between MPI ranks) and calls back into the launcher at the start of every
// run (SETUP), every N steps (COUPLE: the launcher sends the interval to the server; then
// COLLECT: it writes the server's temperatures into the atoms), and when LIGGGHTS writes a
// restart file (CHECKPOINT: the server writes its checkpoint with it).
//
// Overlap (keyword "overlap yes", the default): COUPLE is called at the end of step n and
// COLLECT as late as nothing has yet read a temperature the server is computing, i.e. in
// step n+1 just before its first post_force (where heat/gran computes the contact heat from
// Temp; this fix's post_force is moved to the front of that list) or its pre_exchange on a
// re-neighbouring step (before atoms move between ranks or are sorted; also moved to the
// front). The server integrates while LIGGGHTS does step n+1's integration, neighbouring
// and pair forces. Every value LIGGGHTS uses is the one the blocking exchange gives, so the
// results are the same bit for bit. COLLECT follows COUPLE at once when anything could
// read temperatures in between: output (dump, thermo, restart) due at step n, another
// end_of_step fix due at step n after this one (fix check/timestep/gran excepted), the end
// of the run, or "overlap no".
// The restart file holds the fix's coupling clock and interval (global) and its per-atom
// properties, so a script that reads it and defines the fix again (same ID and style)
// resumes the coupling against a server restored from that checkpoint.
//
// Debian's LIGGGHTS has no plugin loading and Modify::fix_map is private; the style is
// entered through the standard explicit-instantiation access to a private member (legal
// C++: access is not checked in explicit instantiations), with the layout of the very
// headers the library was built from.

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <map>
#include <string>
#include <vector>

#include "atom.h"
#include "comm.h"
#include "error.h"
#include "fix.h"
#include "fix_property_atom.h"
#include "fix_property_global.h"
#include "lammps.h"
#include "modify.h"
#include "mpi.h"
#include "output.h"
#include "update.h"

using namespace LAMMPS_NS;

// ---------------------------------------------------------------------------------------
// access to Modify::fix_map
typedef Fix *(*ParscaleFixCreator)(LAMMPS *, int, char **);
typedef std::map<std::string, ParscaleFixCreator> ParscaleFixMap;

struct FixMapTag {
  typedef ParscaleFixMap *Modify::*type;
  friend type get_member(FixMapTag);
};
template <typename Tag, typename Tag::type Member>
struct Robber {
  friend typename Tag::type get_member(Tag) { return Member; }
};
template struct Robber<FixMapTag, &Modify::fix_map>;

// ... to the order Modify calls the fixes' post_force and pre_exchange in (protected)
struct PostForceListTag {
  typedef int *Modify::*type;
  friend type get_member(PostForceListTag);
};
template struct Robber<PostForceListTag, &Modify::list_post_force>;
struct PreExchangeListTag {
  typedef int *Modify::*type;
  friend type get_member(PreExchangeListTag);
};
template struct Robber<PreExchangeListTag, &Modify::list_pre_exchange>;

// ... and to FixPropertyAtom::variablename (the property name, e.g. convectiveHeatFlux)
struct VariableNameTag {
  typedef char *FixPropertyAtom::*type;
  friend type get_member(VariableNameTag);
};
template struct Robber<VariableNameTag, &FixPropertyAtom::variablename>;

// ---------------------------------------------------------------------------------------
// what the launcher registers
extern "C" {
//: event codes passed to the callback
enum { PARSCALE_SETUP = 1, PARSCALE_COUPLE = 2, PARSCALE_CHECKPOINT = 3, PARSCALE_COLLECT = 4 };
//: callback(ctx, event, elapsed seconds since the last exchange) -> 0 ok, else the launcher
//: has reported the error and the fix stops LIGGGHTS
typedef int (*parscale_callback)(void *ctx, int event, double elapsed);
}

namespace {

double clock_seconds(clockid_t which) {
  timespec ts;
  clock_gettime(which, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

struct Registration {
  parscale_callback callback;
  void *ctx;
  int lumped;  // 1: keep LIGGGHTS' own temperature update (reference run, no server)
};
std::map<LAMMPS *, Registration> registrations;
std::string last_error;

//: per-atom properties the fix creates: ID, default (all scalars, restart yes, no ghosts)
const char *const OWN_PROPERTIES[][2] = {
    {"Tsurf", "0."},              // server's surface temperature, K (written into Temp)
    {"Tmean", "0."},              // server's volume-mean temperature, K
    {"Tcentre", "0."},            // server's centre temperature, K
    {"parscale_held", "0."},      // 1 once the server holds the atom
    {"parscale_Qcontact", "0."},  // sum heatFlux dt since the last exchange, J
    {"parscale_Qsource", "0."},   // sum heatSource dt, J
    {"parscale_h", "0."},         // sum heatTransCoeff dt, W s/(m^2 K)
    {"parscale_hTfluid", "0."},   // sum heatTransCoeff heatFluid dt, W s/m^2
    {"parscale_Tfluid", "0."},    // sum heatFluid dt, K s
};
const int N_OWN = sizeof(OWN_PROPERTIES) / sizeof(OWN_PROPERTIES[0]);
enum { P_TSURF, P_TMEAN, P_TCENTRE, P_HELD, P_QCONTACT, P_QSOURCE, P_H, P_HTF, P_TF };

}  // namespace

class FixParscale : public Fix {
 public:
  FixParscale(LAMMPS *lmp, int narg, char **arg) : Fix(lmp, narg, arg) {
    couple_every = -1;
    elapsed = 0.0;
    coupling_time = 0.0;
    restored = 0;
    overlap = 1;
    pending = 0;
    last_run[0] = last_run[1] = last_run[2] = run_start[0] = run_start[1] = 0.0;
    restart_global = 1;  // the clock goes into restart files
    for (int i = 0; i < N_OWN; i++) own[i] = NULL;
    temp = heat_flux = heat_source = htc = tfluid = NULL;
    temp_fix = NULL;
    if (registrations.find(lmp) == registrations.end())
      error->all(FLERR, "fix parscale: run the input with 'parscale liggghts IN_FILE "
                        "--server ADDR' (the fix talks to the server through it)");
    if (strcmp(arg[1], "all") != 0)
      error->all(FLERR, "fix parscale: the group must be 'all' (the server holds every atom)");
    for (int iarg = 3; iarg < narg; iarg++) {
      if (strcmp(arg[iarg], "couple_every") == 0 && iarg + 1 < narg) {
        couple_every = atoi(arg[++iarg]);
      } else if (strcmp(arg[iarg], "overlap") == 0 && iarg + 1 < narg &&
                 (strcmp(arg[iarg + 1], "yes") == 0 || strcmp(arg[iarg + 1], "no") == 0)) {
        overlap = strcmp(arg[++iarg], "yes") == 0;
      } else if (strcmp(arg[iarg], "reneighbor_at_least_every") == 0 && iarg + 1 < narg) {
        ++iarg;  // ParScale's couple/pascal keyword; no meaning here
      } else {
        char msg[512];
        snprintf(msg, sizeof msg,
                 "fix %s: unknown keyword '%s' (or a value missing); expected 'fix ID all %s "
                 "couple_every N [overlap yes|no]'",
                 style, arg[iarg], style);
        error->all(FLERR, msg);
      }
    }
    if (couple_every < 1)
      error->all(FLERR, "fix parscale: needs 'couple_every N' with N >= 1 (DEM steps per "
                        "coupling step)");
    nevery = 1;  // end_of_step every step: the accumulation
    time_depend = 1;
    for (int f = 0; f < modify->nfix; f++)
      if (modify->fix[f] && modify->fix[f] != this &&
          (strcmp(modify->fix[f]->style, "parscale") == 0 ||
           strcmp(modify->fix[f]->style, "couple/pascal") == 0))
        error->all(FLERR, "fix parscale: only one parscale fix per input");
  }

  int setmask() { return FixConst::END_OF_STEP | FixConst::POST_FORCE | FixConst::PRE_EXCHANGE; }

  void post_create() {
    for (int p = 0; p < N_OWN; p++) {
      const char *args[9] = {OWN_PROPERTIES[p][0], "all", "property/atom", OWN_PROPERTIES[p][0],
                             "scalar", "yes", "no", "no", OWN_PROPERTIES[p][1]};
      if (!modify->find_fix_property(OWN_PROPERTIES[p][0], "property/atom", "scalar", 0, 0,
                                     style, false))
        modify->add_fix_property_atom(9, const_cast<char **>(args), style);
    }
  }

  void init() {
    find_pointers();
    if (!temp || !heat_flux)
      error->all(FLERR, "fix parscale: no per-atom Temp/heatFlux; define 'fix heattransfer all "
                        "heat/gran/conduction initial_temperature T0' (with thermalConductivity "
                        "and thermalCapacity) before the first run");
    if (!registrations[lmp].lumped) {
      int ste = modify->find_fix("ste_heattransfer");
      if (ste < 0)
        error->all(FLERR, "fix parscale: no fix ste_heattransfer (made by heat/gran) to switch "
                          "LIGGGHTS' own temperature update off");
      const char *stop[2] = {"integrate", "stop"};
      modify->fix[ste]->modify_param(2, const_cast<char **>(stop));
    }
  }

  void setup(int) {
    pending = 0;
    call(PARSCALE_SETUP);
    // this fix first in post_force and pre_exchange: a pending exchange is collected
    // before any other fix of the step reads a temperature (Modify rebuilds both lists at
    // every run's init, before this setup)
    int me = -1;
    for (int f = 0; f < modify->nfix; f++)
      if (modify->fix[f] == this) me = f;
    to_front(modify->*get_member(PostForceListTag()), modify->n_post_force, me);
    to_front(modify->*get_member(PreExchangeListTag()), modify->n_pre_exchange, me);
    run_start[0] = clock_seconds(CLOCK_PROCESS_CPUTIME_ID);
    run_start[1] = clock_seconds(CLOCK_MONOTONIC);
  }

  // step n+1 of a pending exchange: collect before atoms move (re-neighbouring) ...
  void pre_exchange() {
    if (pending) collect();
  }

  // ... or before heat/gran's contact heat (and any other post_force) reads Temp; the
  // ghost atoms' Temp is then sent on again (LIGGGHTS sent it at initial_integrate)
  void post_force(int) {
    if (pending) {
      collect();
      if (temp_fix) temp_fix->do_forward_comm();
    }
  }

  void end_of_step() {
    find_pointers();
    const double dt = update->dt;
    const int nlocal = atom->nlocal;
    double *qc = own[P_QCONTACT], *qs = own[P_QSOURCE];
    for (int i = 0; i < nlocal; i++) qc[i] += heat_flux[i] * dt;
    if (heat_source)
      for (int i = 0; i < nlocal; i++) qs[i] += heat_source[i] * dt;
    if (htc && tfluid) {
      double *h = own[P_H], *htf = own[P_HTF], *tf = own[P_TF];
      for (int i = 0; i < nlocal; i++) {
        h[i] += htc[i] * dt;
        htf[i] += htc[i] * tfluid[i] * dt;
        tf[i] += tfluid[i] * dt;
      }
    }
    elapsed += dt;
    if (update->ntimestep % couple_every == 0) {
      couple();
      if (!overlap || read_before_next_step()) collect();
    }
  }

  void post_run() {
    if (elapsed > 0.0) couple();  // a run ending between coupling steps: exchange now
    if (pending) collect();
    last_run[0] = clock_seconds(CLOCK_PROCESS_CPUTIME_ID) - run_start[0];
    last_run[1] = run_start[1];
    last_run[2] = clock_seconds(CLOCK_MONOTONIC);
  }

  // restart files: the server writes its checkpoint now (every rank's last exchange is
  // done: the barrier), the file gets the coupling clock and the open interval's length
  void write_restart(FILE *fp) {
    if (pending) collect();
    MPI_Barrier(world);
    call(PARSCALE_CHECKPOINT);
    if (comm->me == 0) {
      double list[2] = {coupling_time, elapsed};
      int size = 2 * sizeof(double);
      fwrite(&size, sizeof(int), 1, fp);
      fwrite(list, sizeof(double), 2, fp);
    }
  }

  void restart(char *buf) {
    double *list = reinterpret_cast<double *>(buf);
    coupling_time = list[0];
    elapsed = list[1];
    restored = 1;
  }

  double elapsed;        // s since the last exchange (the same on every rank)
  double coupling_time;  // s coupled since the fix was first defined (restart files keep it)
  int restored;          // 1: clock and per-atom properties came from a restart file
  int couple_every;
  int overlap;  // 1: collect each exchange in the next step (see the top of the file)
  int pending;  // 1: an exchange is sent and not yet collected
  //: the last run (setup to post_run): CPU s of this process, CLOCK_MONOTONIC s at its
  //: start and end
  double last_run[3];
  double run_start[2];

 private:
  // send the interval's sums to the server (the launcher keeps the request pending)
  void couple() {
    call(PARSCALE_COUPLE);
    pending = 1;
    coupling_time += elapsed;
    elapsed = 0.0;
    find_pointers();
    const int nlocal = atom->nlocal;
    for (int p = P_QCONTACT; p <= P_TF; p++)
      for (int i = 0; i < nlocal; i++) own[p][i] = 0.0;
  }

  // the server's temperatures into Temp, Tsurf, Tmean, Tcentre
  void collect() {
    pending = 0;
    call(PARSCALE_COLLECT);
  }

  // whether anything may read temperatures between this end_of_step and the next step's
  // post_force: output due now, or another end_of_step fix after this one due now
  bool read_before_next_step() {
    if (update->ntimestep == output->next) return true;
    bool after = false;
    for (int f = 0; f < modify->nfix; f++) {
      Fix *fix = modify->fix[f];
      if (fix == this) {
        after = true;
      } else if (after && (modify->fmask[f] & FixConst::END_OF_STEP) && fix->nevery > 0 &&
                 update->ntimestep % fix->nevery == 0 &&
                 strcmp(fix->style, "check/timestep/gran") != 0) {
        return true;
      }
    }
    return false;
  }

  static void to_front(int *list, int n, int fix_index) {
    for (int k = 1; k < n; k++)
      if (list[k] == fix_index) {
        for (int j = k; j > 0; j--) list[j] = list[j - 1];
        list[0] = fix_index;
        return;
      }
  }

  void call(int event) {
    Registration &r = registrations[lmp];
    if (r.callback(r.ctx, event, elapsed) != 0) {
      // the launcher has printed the error; say it on the screen too, then stop everyone
      const char *text = last_error.empty() ? "parscale: coupling failed" : last_error.c_str();
      if (screen) {
        fprintf(screen, "ERROR on proc %d: %s\n", comm->me, text);
        fflush(screen);
      }
      error->one(FLERR, text);
    }
  }

  double *property(const char *name) {
    Fix *f = modify->find_fix_property(name, "property/atom", "scalar", 0, 0, style, false);
    return f ? f->vector_atom : NULL;
  }

  void find_pointers() {  // arrays move when atoms are inserted: every time
    for (int p = 0; p < N_OWN; p++) own[p] = property(OWN_PROPERTIES[p][0]);
    temp_fix = static_cast<FixPropertyAtom *>(
        modify->find_fix_property("Temp", "property/atom", "scalar", 0, 0, style, false));
    temp = temp_fix ? temp_fix->vector_atom : NULL;
    heat_flux = property("heatFlux");
    heat_source = property("heatSource");
    htc = property("heatTransCoeff");
    tfluid = property("heatFluid");
  }

  double *own[N_OWN];
  double *temp, *heat_flux, *heat_source, *htc, *tfluid;
  FixPropertyAtom *temp_fix;
};

static Fix *create_fix_parscale(LAMMPS *lmp, int narg, char **arg) {
  return new FixParscale(lmp, narg, arg);
}

// ---------------------------------------------------------------------------------------
// the C interface the launcher loads with ctypes
extern "C" {

//: Add the fix styles "parscale" and "couple/pascal" to the LIGGGHTS instance ``handle``
//: (the pointer lammps_open_no_mpi gave), with the callback the fix calls.
int parscale_register(void *handle, parscale_callback callback, void *ctx, int lumped) {
  LAMMPS *lmp = static_cast<LAMMPS *>(handle);
  ParscaleFixMap *map = lmp->modify->*get_member(FixMapTag());
  (*map)["parscale"] = &create_fix_parscale;
  (*map)["couple/pascal"] = &create_fix_parscale;
  Registration r = {callback, ctx, lumped};
  registrations[lmp] = r;
  return 0;
}

//: The message the fix stops LIGGGHTS with after a failed callback.
void parscale_set_error(const char *text) { last_error = text ? text : ""; }

static FixParscale *find_parscale(LAMMPS *lmp) {
  for (int f = 0; f < lmp->modify->nfix; f++) {
    FixParscale *fix = dynamic_cast<FixParscale *>(lmp->modify->fix[f]);
    if (fix) return fix;
  }
  return NULL;
}

//: couple_every of the parscale fix, or 0 when the input defines none (yet).
int parscale_couple_every(void *handle) {
  FixParscale *fix = find_parscale(static_cast<LAMMPS *>(handle));
  return fix ? fix->couple_every : 0;
}

//: The parscale fix's coupling clock, s (0 without a fix); ``*restored`` 1 when it came
//: from a LIGGGHTS restart file.
double parscale_time(void *handle, int *restored) {
  FixParscale *fix = find_parscale(static_cast<LAMMPS *>(handle));
  *restored = fix ? fix->restored : 0;
  return fix ? fix->coupling_time : 0.0;
}

//: The fixes defined now, one line each: "ID STYLE [property name]".
//: The returned string lives until the next call.
const char *parscale_fixes(void *handle) {
  static std::string text;
  LAMMPS *lmp = static_cast<LAMMPS *>(handle);
  text.clear();
  for (int f = 0; f < lmp->modify->nfix; f++) {
    Fix *fix = lmp->modify->fix[f];
    text += fix->id;
    text += " ";
    text += fix->style;
    FixPropertyAtom *pa = dynamic_cast<FixPropertyAtom *>(fix);
    char *name = pa ? pa->*get_member(VariableNameTag()) : NULL;
    if (name) {
      text += " ";
      text += name;
    }
    text += "\n";
  }
  return text.c_str();
}

//: Value of a ``property/global NAME peratomtype`` for atom type ``type`` (from 1); NaN
//: when no such property exists or the type is past its end.
double parscale_peratomtype(void *handle, const char *name, int type) {
  LAMMPS *lmp = static_cast<LAMMPS *>(handle);
  Fix *f = lmp->modify->find_fix_property(name, "property/global", "peratomtype", 0, 0,
                                          "parscale", false);
  FixPropertyGlobal *g = dynamic_cast<FixPropertyGlobal *>(f);
  if (!g || type < 1 || type > g->size_vector) return NAN;
  return g->compute_vector(type - 1);
}

//: The last run of the parscale fix (its setup to its post_run): ``out[0]`` CPU seconds of
//: this process (all threads), ``out[1]``, ``out[2]`` CLOCK_MONOTONIC at its start and end
//: (s); zeros without a fix or a finished run.
void parscale_last_run(void *handle, double *out) {
  FixParscale *fix = find_parscale(static_cast<LAMMPS *>(handle));
  for (int k = 0; k < 3; k++) out[k] = fix ? fix->last_run[k] : 0.0;
}

int parscale_rank(void *handle) { return static_cast<LAMMPS *>(handle)->comm->me; }
int parscale_nprocs(void *handle) { return static_cast<LAMMPS *>(handle)->comm->nprocs; }

//: Sum of ``n`` doubles over all ranks, in place.
void parscale_allreduce_sum(void *handle, double *values, int n) {
  LAMMPS *lmp = static_cast<LAMMPS *>(handle);
  std::vector<double> in(values, values + n);
  MPI_Allreduce(in.data(), values, n, MPI_DOUBLE, MPI_SUM, lmp->world);
}

//: All ranks' ``ids`` concatenated in rank order; ``*out`` is malloc'd (parscale_free).
int parscale_allgather_ids(void *handle, const int *ids, int n, int **out) {
  LAMMPS *lmp = static_cast<LAMMPS *>(handle);
  int nprocs = lmp->comm->nprocs;
  std::vector<int> counts(nprocs), displs(nprocs);
  MPI_Allgather(&n, 1, MPI_INT, counts.data(), 1, MPI_INT, lmp->world);
  int total = 0;
  for (int r = 0; r < nprocs; r++) {
    displs[r] = total;
    total += counts[r];
  }
  *out = static_cast<int *>(malloc(sizeof(int) * (total > 0 ? total : 1)));
  MPI_Allgatherv(const_cast<int *>(ids), n, MPI_INT, *out, counts.data(), displs.data(), MPI_INT,
                 lmp->world);
  return total;
}

void parscale_free(void *p) { free(p); }

//: MPI_Finalize unless done (under mpirun a rank must finalize before it exits).
void parscale_finalize() {
  int done = 0;
  MPI_Finalized(&done);
  if (!done) MPI_Finalize();
}

}  // extern "C"
