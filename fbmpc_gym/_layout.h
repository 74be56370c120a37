/* The layout tables of the package's C extensions (envs/_step.c, agents/_presolve.c).
 *
 * A struct shared with Python is declared once, as an X-macro list of X(type, kind, name)
 * fields (kind: p a pointer, i an int64_t, d a double). The list expands to the struct and to
 * a table of fbmpc_field rows, the last with name NULL and offset sizeof(struct);
 * fbmpc_gym/_extensions.py builds the ctypes mirror from the table and checks it. */
#ifndef FBMPC_LAYOUT_H
#define FBMPC_LAYOUT_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    const char *name;
    int64_t offset;
    int64_t kind;
} fbmpc_field;

/* The X(...) callback that declares a field. */
#define FBMPC_DECLARE_FIELD(type, kind, name) type name;
/* A table row of field `name` of `struct_type`. */
#define FBMPC_LAYOUT_ROW(struct_type, kind, name) {#name, (int64_t)offsetof(struct_type, name), #kind[0]},
/* The table's last row. */
#define FBMPC_LAYOUT_END(struct_type) {NULL, (int64_t)sizeof(struct_type), 0}

#endif
