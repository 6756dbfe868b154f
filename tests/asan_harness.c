/* A standalone caller of CasADi external functions, for sanitizer builds of the libraries'
   C (tests/test_c_templates.py appends it to a library's source, after
   "#define QT_HARNESS_FUNCTIONS X(f) X(g) ...").

   usage: harness FOLDER
   Calls every function once, as casadi.external would: inputs from FOLDER/<f>.in (each
   input's nonzeros after the other, doubles), outputs to FOLDER/<f>.out (alike). Every array
   (each input and output, arg, res, iw, w) is allocated on its own with exactly the size the
   function reports (<f>_work, <f>_sparsity_in/out), so that AddressSanitizer reports any access
   outside it. Exit status 0, or 1 when a function fails or a file cannot be read. */
#include <stdio.h>
#include <stdlib.h>

typedef struct {
  const char* name;
  casadi_int (*n_in)(void);
  casadi_int (*n_out)(void);
  const casadi_int* (*sparsity_in)(casadi_int);
  const casadi_int* (*sparsity_out)(casadi_int);
  int (*work)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);
  int (*eval)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
} qt_function;

#define X(f) {#f, f##_n_in, f##_n_out, f##_sparsity_in, f##_sparsity_out, f##_work, f},
static const qt_function qt_functions[] = {QT_HARNESS_FUNCTIONS};
#undef X

/* Nonzeros of a sparsity in CasADi's compact form (rows, columns, 1 when dense, else the
   column offsets and the row indices). */
static size_t qt_nnz(const casadi_int* sp) {
  return (size_t) (sp[2] == 1 ? sp[0] * sp[1] : sp[2 + sp[1]]);
}

/* n doubles from fp into a new array of exactly n entries (0 when reading fails). */
static casadi_real* qt_read(FILE* fp, size_t n) {
  casadi_real* v = malloc(n * sizeof *v);
  if (v && fread(v, sizeof *v, n, fp) != n) {
    free(v);
    v = 0;
  }
  return v;
}

static int qt_run(const qt_function* f, const char* folder) {
  casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0, i;
  casadi_int n_in = f->n_in(), n_out = f->n_out();
  const casadi_real** arg;
  casadi_real **in, **res;
  casadi_int* iw;
  casadi_real* w;
  char path[4096];
  FILE* fp;
  int status = 0;
  f->work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  in = malloc((size_t) n_in * sizeof *in);
  arg = malloc((size_t) sz_arg * sizeof *arg);
  res = malloc((size_t) sz_res * sizeof *res);
  iw = malloc((size_t) sz_iw * sizeof *iw);
  w = malloc((size_t) sz_w * sizeof *w);
  snprintf(path, sizeof path, "%s/%s.in", folder, f->name);
  fp = fopen(path, "rb");
  if (!fp || !in || !arg || !res || (sz_iw && !iw) || (sz_w && !w)) return 1;
  for (i = 0; i < n_in; ++i) {
    arg[i] = in[i] = qt_read(fp, qt_nnz(f->sparsity_in(i)));
    if (!in[i]) status = 1;
  }
  fclose(fp);
  for (i = 0; i < n_out; ++i) res[i] = malloc(qt_nnz(f->sparsity_out(i)) * sizeof **res);
  if (!status) status = f->eval(arg, res, iw, w, 0) != 0;
  snprintf(path, sizeof path, "%s/%s.out", folder, f->name);
  fp = fopen(path, "wb");
  if (!fp) status = 1;
  for (i = 0; i < n_out; ++i) {
    if (fp) fwrite(res[i], sizeof **res, qt_nnz(f->sparsity_out(i)), fp);
    free(res[i]);
  }
  if (fp) fclose(fp);
  for (i = 0; i < n_in; ++i) free(in[i]);
  free(in);
  free(arg);
  free(res);
  free(iw);
  free(w);
  return status;
}

int main(int argc, char** argv) {
  size_t k;
  if (argc != 2) return 2;
  for (k = 0; k < sizeof qt_functions / sizeof qt_functions[0]; ++k) {
    if (qt_run(&qt_functions[k], argv[1])) {
      fprintf(stderr, "%s failed\n", qt_functions[k].name);
      return 1;
    }
  }
  return 0;
}
