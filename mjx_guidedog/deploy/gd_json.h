/* A small strict JSON reader (RFC 8259) for the deployment loop: the export description and the
 * FT motion file. No NaN/Infinity, depth-limited, every error with its line and column. */
#ifndef GD_JSON_H
#define GD_JSON_H

#include <stddef.h>

typedef enum { GJ_NULL, GJ_BOOL, GJ_NUMBER, GJ_STRING, GJ_ARRAY, GJ_OBJECT } gj_type;

typedef struct gj_value {
  gj_type type;
  int boolean;
  double number;
  int is_integer;          /* the number was written without fraction or exponent */
  char *string;            /* GJ_STRING: NUL-terminated UTF-8 */
  int n;                   /* GJ_ARRAY / GJ_OBJECT: number of items */
  struct gj_value **items; /* GJ_ARRAY / GJ_OBJECT: the values */
  char **keys;             /* GJ_OBJECT: the keys */
} gj_value;

/* Parse text[0..len) (need not be NUL-terminated). Returns NULL on error with a message in err. */
gj_value *gj_parse(const char *text, size_t len, char *err, size_t errlen);
void gj_free(gj_value *v);
/* Member of an object (NULL if v is not an object or has no such key). */
const gj_value *gj_get(const gj_value *v, const char *key);
const char *gj_type_name(gj_type t);

#endif
