/* A compile-time check in C99 (the build is -std=c99: no _Static_assert): a false
 * condition declares an array of size -1, and the build fails naming `name`. At file
 * scope only (a typedef inside a function is an unused local typedef under -Wall). */
#ifndef FW_ASSERT_H
#define FW_ASSERT_H

#define FW_STATIC_ASSERT(cond, name) typedef char fw_static_assert_##name[(cond) ? 1 : -1]

#endif
