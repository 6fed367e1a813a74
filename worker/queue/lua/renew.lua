-- KEYS: job. ARGV: P, token, lease_expires_at, step ('' for a plain heartbeat), total.
-- Returns 0 (lease lost), 1 (held), 2 (held, cancellation requested).
local key = KEYS[1]
if not holds(key, ARGV[2]) then return 0 end
local s = redis.call('HMGET', key, 'stream', 'entry_id', 'worker_id', 'cancel_requested')
redis.call('XCLAIM', s[1], 'workers', s[3], 0, s[2], 'JUSTID')
redis.call('HSET', key, 'lease_expires_at', ARGV[3])
if ARGV[4] ~= '' then redis.call('HSET', key, 'progress_step', ARGV[4], 'progress_total', ARGV[5]) end
if s[4] == '1' then return 2 end
return 1
