/* Strict JSON reader: see gd_json.h. */
#include "gd_json.h"

#include <ctype.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define GJ_MAX_DEPTH 64

typedef struct {
  const char *s;
  size_t len, pos;
  char *err;
  size_t errlen;
  int failed;
} gj_parser;

static void gj_fail(gj_parser *p, const char *fmt, ...) {
  if (p->failed) return;
  p->failed = 1;
  int line = 1, col = 1;
  for (size_t i = 0; i < p->pos && i < p->len; i++) {
    if (p->s[i] == '\n') { line++; col = 1; } else { col++; }
  }
  char msg[200];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(msg, sizeof msg, fmt, ap);
  va_end(ap);
  if (p->err && p->errlen) snprintf(p->err, p->errlen, "%s at line %d column %d", msg, line, col);
}

static void gj_skip_ws(gj_parser *p) {
  while (p->pos < p->len) {
    char c = p->s[p->pos];
    if (c == ' ' || c == '\t' || c == '\n' || c == '\r') p->pos++;
    else break;
  }
}

static gj_value *gj_new(gj_parser *p, gj_type t) {
  gj_value *v = calloc(1, sizeof *v);
  if (!v) { gj_fail(p, "out of memory"); return NULL; }
  v->type = t;
  return v;
}

void gj_free(gj_value *v) {
  if (!v) return;
  if (v->items) {
    for (int i = 0; i < v->n; i++) gj_free(v->items[i]);
    free(v->items);
  }
  if (v->keys) {
    for (int i = 0; i < v->n; i++) free(v->keys[i]);
    free(v->keys);
  }
  free(v->string);
  free(v);
}

static int gj_hex(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

/* Parses a string starting at the opening quote; returns a malloc'ed NUL-terminated copy. */
static char *gj_string(gj_parser *p) {
  p->pos++; /* opening quote */
  size_t cap = 16, n = 0;
  char *out = malloc(cap);
  if (!out) { gj_fail(p, "out of memory"); return NULL; }
  for (;;) {
    if (p->pos >= p->len) { gj_fail(p, "unterminated string"); free(out); return NULL; }
    unsigned char c = (unsigned char)p->s[p->pos++];
    unsigned long cp;
    if (c == '"') break;
    if (c < 0x20) { p->pos--; gj_fail(p, "control character in string"); free(out); return NULL; }
    if (c != '\\') {
      cp = c; /* raw byte (UTF-8 passes through unchanged) */
      if (n + 1 >= cap) {
        char *t = realloc(out, cap *= 2);
        if (!t) { gj_fail(p, "out of memory"); free(out); return NULL; }
        out = t;
      }
      out[n++] = (char)cp;
      continue;
    }
    if (p->pos >= p->len) { gj_fail(p, "unterminated escape"); free(out); return NULL; }
    char e = p->s[p->pos++];
    switch (e) {
      case '"': cp = '"'; break;
      case '\\': cp = '\\'; break;
      case '/': cp = '/'; break;
      case 'b': cp = '\b'; break;
      case 'f': cp = '\f'; break;
      case 'n': cp = '\n'; break;
      case 'r': cp = '\r'; break;
      case 't': cp = '\t'; break;
      case 'u': {
        if (p->pos + 4 > p->len) { gj_fail(p, "truncated \\u escape"); free(out); return NULL; }
        cp = 0;
        for (int i = 0; i < 4; i++) {
          int h = gj_hex(p->s[p->pos + i]);
          if (h < 0) { gj_fail(p, "bad \\u escape"); free(out); return NULL; }
          cp = cp * 16 + (unsigned long)h;
        }
        p->pos += 4;
        if (cp == 0) { gj_fail(p, "\\u0000 in string"); free(out); return NULL; }
        break;
      }
      default:
        p->pos--;
        gj_fail(p, "bad escape '\\%c'", e);
        free(out);
        return NULL;
    }
    /* UTF-8 encode (surrogates are passed through as 3-byte sequences: the export never has them) */
    char buf[4];
    int k;
    if (cp < 0x80) { buf[0] = (char)cp; k = 1; }
    else if (cp < 0x800) { buf[0] = (char)(0xC0 | (cp >> 6)); buf[1] = (char)(0x80 | (cp & 0x3F)); k = 2; }
    else { buf[0] = (char)(0xE0 | (cp >> 12)); buf[1] = (char)(0x80 | ((cp >> 6) & 0x3F));
           buf[2] = (char)(0x80 | (cp & 0x3F)); k = 3; }
    while (n + (size_t)k + 1 >= cap) {
      char *t = realloc(out, cap *= 2);
      if (!t) { gj_fail(p, "out of memory"); free(out); return NULL; }
      out = t;
    }
    memcpy(out + n, buf, (size_t)k);
    n += (size_t)k;
  }
  out[n] = '\0';
  return out;
}

static gj_value *gj_value_at(gj_parser *p, int depth);

static int gj_push(gj_parser *p, gj_value *v, gj_value *item, char *key, int *cap) {
  if (v->n >= *cap) {
    int nc = *cap ? *cap * 2 : 8;
    gj_value **ni = realloc(v->items, (size_t)nc * sizeof *ni);
    if (!ni) { gj_fail(p, "out of memory"); return 0; }
    v->items = ni;
    if (v->type == GJ_OBJECT) {
      char **nk = realloc(v->keys, (size_t)nc * sizeof *nk);
      if (!nk) { gj_fail(p, "out of memory"); return 0; }
      v->keys = nk;
    }
    *cap = nc;
  }
  v->items[v->n] = item;
  if (v->type == GJ_OBJECT) v->keys[v->n] = key;
  v->n++;
  return 1;
}

static gj_value *gj_number(gj_parser *p) {
  size_t start = p->pos;
  int integer = 1;
  if (p->pos < p->len && p->s[p->pos] == '-') p->pos++;
  if (p->pos >= p->len) { gj_fail(p, "truncated number"); return NULL; }
  if (p->s[p->pos] == '0') {
    p->pos++;
  } else if (p->s[p->pos] >= '1' && p->s[p->pos] <= '9') {
    while (p->pos < p->len && isdigit((unsigned char)p->s[p->pos])) p->pos++;
  } else {
    gj_fail(p, "bad number");
    return NULL;
  }
  if (p->pos < p->len && p->s[p->pos] == '.') {
    integer = 0;
    p->pos++;
    if (p->pos >= p->len || !isdigit((unsigned char)p->s[p->pos])) { gj_fail(p, "bad number"); return NULL; }
    while (p->pos < p->len && isdigit((unsigned char)p->s[p->pos])) p->pos++;
  }
  if (p->pos < p->len && (p->s[p->pos] == 'e' || p->s[p->pos] == 'E')) {
    integer = 0;
    p->pos++;
    if (p->pos < p->len && (p->s[p->pos] == '+' || p->s[p->pos] == '-')) p->pos++;
    if (p->pos >= p->len || !isdigit((unsigned char)p->s[p->pos])) { gj_fail(p, "bad number"); return NULL; }
    while (p->pos < p->len && isdigit((unsigned char)p->s[p->pos])) p->pos++;
  }
  size_t n = p->pos - start;
  char buf[64];
  if (n >= sizeof buf) { p->pos = start; gj_fail(p, "number too long"); return NULL; }
  memcpy(buf, p->s + start, n);
  buf[n] = '\0';
  gj_value *v = gj_new(p, GJ_NUMBER);
  if (!v) return NULL;
  v->number = strtod(buf, NULL);
  v->is_integer = integer;
  return v;
}

static int gj_literal(gj_parser *p, const char *word) {
  size_t n = strlen(word);
  if (p->pos + n <= p->len && memcmp(p->s + p->pos, word, n) == 0) {
    p->pos += n;
    return 1;
  }
  return 0;
}

static gj_value *gj_value_at(gj_parser *p, int depth) {
  if (depth > GJ_MAX_DEPTH) { gj_fail(p, "nesting deeper than %d", GJ_MAX_DEPTH); return NULL; }
  gj_skip_ws(p);
  if (p->pos >= p->len) { gj_fail(p, "unexpected end of file"); return NULL; }
  char c = p->s[p->pos];
  if (c == '{' || c == '[') {
    int obj = c == '{';
    char close = obj ? '}' : ']';
    gj_value *v = gj_new(p, obj ? GJ_OBJECT : GJ_ARRAY);
    if (!v) return NULL;
    int cap = 0;
    p->pos++;
    gj_skip_ws(p);
    if (p->pos < p->len && p->s[p->pos] == close) { p->pos++; return v; }
    for (;;) {
      char *key = NULL;
      gj_skip_ws(p);
      if (obj) {
        if (p->pos >= p->len || p->s[p->pos] != '"') { gj_fail(p, "expected a string key"); gj_free(v); return NULL; }
        key = gj_string(p);
        if (!key) { gj_free(v); return NULL; }
        gj_skip_ws(p);
        if (p->pos >= p->len || p->s[p->pos] != ':') { gj_fail(p, "expected ':'"); free(key); gj_free(v); return NULL; }
        p->pos++;
      }
      gj_value *item = gj_value_at(p, depth + 1);
      if (!item) { free(key); gj_free(v); return NULL; }
      if (!gj_push(p, v, item, key, &cap)) { free(key); gj_free(item); gj_free(v); return NULL; }
      gj_skip_ws(p);
      if (p->pos >= p->len) { gj_fail(p, "unexpected end of file in %s", obj ? "object" : "array"); gj_free(v); return NULL; }
      if (p->s[p->pos] == ',') { p->pos++; continue; }
      if (p->s[p->pos] == close) { p->pos++; return v; }
      gj_fail(p, "expected ',' or '%c'", close);
      gj_free(v);
      return NULL;
    }
  }
  if (c == '"') {
    char *s = gj_string(p);
    if (!s) return NULL;
    gj_value *v = gj_new(p, GJ_STRING);
    if (!v) { free(s); return NULL; }
    v->string = s;
    return v;
  }
  if (c == '-' || (c >= '0' && c <= '9')) return gj_number(p);
  if (gj_literal(p, "true") || gj_literal(p, "false")) {
    gj_value *v = gj_new(p, GJ_BOOL);
    if (v) v->boolean = p->s[p->pos - 1] == 'e' && p->s[p->pos - 2] == 'u';
    return v;
  }
  if (gj_literal(p, "null")) return gj_new(p, GJ_NULL);
  gj_fail(p, "unexpected character '%c'", isprint((unsigned char)c) ? c : '?');
  return NULL;
}

gj_value *gj_parse(const char *text, size_t len, char *err, size_t errlen) {
  gj_parser p = {text, len, 0, err, errlen, 0};
  if (err && errlen) err[0] = '\0';
  gj_value *v = gj_value_at(&p, 0);
  if (!v) return NULL;
  gj_skip_ws(&p);
  if (p.pos != p.len) {
    gj_fail(&p, "trailing characters after the JSON value");
    gj_free(v);
    return NULL;
  }
  return v;
}

const gj_value *gj_get(const gj_value *v, const char *key) {
  if (!v || v->type != GJ_OBJECT) return NULL;
  for (int i = 0; i < v->n; i++)
    if (strcmp(v->keys[i], key) == 0) return v->items[i];
  return NULL;
}

const char *gj_type_name(gj_type t) {
  switch (t) {
    case GJ_NULL: return "null";
    case GJ_BOOL: return "a boolean";
    case GJ_NUMBER: return "a number";
    case GJ_STRING: return "a string";
    case GJ_ARRAY: return "an array";
    case GJ_OBJECT: return "an object";
  }
  return "?";
}
