-- Shared helpers, prepended to every script (after the `#!lua` line that makes Redis 7 check, in a
-- cluster, that a script stays in one slot). No script builds a key name: every key it touches is one
-- of its KEYS, named by worker/queue/redis.py (RedisKeys), and a queue's keys share one hash tag.
-- Scripts about one job take the same first six KEYS (RedisJobQueue._job_keys):
-- job hash, its stream, queued:<preset>, running:<preset>, owner:<owner>:queued, webhooks.
local ANONYMOUS = 'anonymous'
local JOB, STREAM, WEBHOOKS = KEYS[1], KEYS[2], KEYS[6]
local SETS = {queued = KEYS[3], running = KEYS[4], owner_queued = KEYS[5]}
-- Move the job to new_status, keeping the per-status sorted sets (score: submission sequence) in step.
local function transition(id, new_status)
  local f = redis.call('HMGET', JOB, 'status', 'seq')
  local old, seq = f[1], f[2]
  if old == 'queued' then
    redis.call('ZREM', SETS.queued, id)
    redis.call('ZREM', SETS.owner_queued, id)
  end
  if old == 'running' then redis.call('ZREM', SETS.running, id) end
  if new_status == 'queued' then
    redis.call('ZADD', SETS.queued, seq, id)
    redis.call('ZADD', SETS.owner_queued, seq, id)
  end
  if new_status == 'running' then redis.call('ZADD', SETS.running, seq, id) end
  redis.call('HSET', JOB, 'status', new_status)
end
-- A terminal state: acknowledge and delete the stream entry, let the record expire, and make a
-- pending webhook due now.
local function finish(id, new_status, now, expires_at, record_ttl_s, code, message)
  transition(id, new_status)
  redis.call('HSET', JOB, 'finished_at', now, 'expires_at', expires_at)
  if code ~= '' then redis.call('HSET', JOB, 'error_code', code, 'error_message', message) end
  redis.call('HDEL', JOB, 'payload', 'lease_token')
  local entry = redis.call('HGET', JOB, 'entry_id')
  if entry then
    redis.call('XACK', STREAM, 'workers', entry)
    redis.call('XDEL', STREAM, entry)
  end
  redis.call('EXPIRE', JOB, record_ttl_s)
  if redis.call('HGET', JOB, 'webhook_status') == 'pending' then redis.call('ZADD', WEBHOOKS, now, id) end
end
local function holds(token)
  local f = redis.call('HMGET', JOB, 'status', 'lease_token')
  return f[1] == 'running' and f[2] == token
end
