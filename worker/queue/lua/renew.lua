-- KEYS: the six job keys. ARGV: token, lease_expires_at, step ('' for a plain heartbeat), total.
-- Returns 0 (lease lost), 1 (held), 2 (held, cancellation requested).
if not holds(ARGV[1]) then return 0 end
local s = redis.call('HMGET', JOB, 'entry_id', 'worker_id', 'cancel_requested')
redis.call('XCLAIM', STREAM, 'workers', s[2], 0, s[1], 'JUSTID')
redis.call('HSET', JOB, 'lease_expires_at', ARGV[2])
if ARGV[3] ~= '' then redis.call('HSET', JOB, 'progress_step', ARGV[3], 'progress_total', ARGV[4]) end
if s[3] == '1' then return 2 end
return 1
